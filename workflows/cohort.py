"""The cohort run (``ctc-cad run``) and the demo (``ctc-cad demo``)."""

from __future__ import annotations

import csv
import logging
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import dask
import numpy as np

from ctc_cad.storage import results as rs
from ctc_cad.storage.location import RemotePath, location
from ctc_cad.storage.paths import (
    RESERVED_RESULT_NAMES,
    UnsafePathError,
    check_dataset_id,
    check_reserved_names,
    is_within,
    overlaps,
)
from ctc_cad.storage.volume import DEFAULT_MAX_VOXELS, read_attrs, verify_store
from ctc_cad.tasks.methods import PAPER_METHODS, parse_methods

from . import dataset as ds_graph
from .guard import one_line

if TYPE_CHECKING:
    from dask.delayed import Delayed

from .schedulers import (
    DEFAULT_CONNECT_TIMEOUT,
    DEFAULT_WORKER_TIMEOUT,
    SchedulerError,
    check_scheduler,
    compute_all,
    parse_memory_limit,
    probe_scheduler,
    task_memory_budget,
)

log = logging.getLogger("ctc_cad")
MAX_WARNED_SHOWN = 3  # datasets whose acquisition warnings (or psf notes) are printed; summary.json has all

MAX_MESH_CHUNKS = 4096  # a paper-scale CT makes ~80 at the default 100 mm
# peak memory of a dataset's mesh task per voxel of its volume: the blocked mesh stage measured
# 6.1 B (0.70 GB at 437 x 512^2) and 3.1 B (0.70 GB at 855 x 512^2; BENCHMARKS.md, "Blocked mesh
# stage"), the unblocked one 25 B; docs/robustness.md, "Memory budget"
MESH_BYTES_PER_VOXEL = 10.0


def run_parameters(estimators, chunk_mm=None, model=None) -> dict:
    """Everything that changes a dataset's results (chunk size does not, by design)."""
    from ctc_cad.tasks import patch

    from .classify import model_fingerprint

    params = {
        # (psf only when set: results of runs before adaptive-psf existed stay current)
        "estimators": [{k: v for k, v in e.__dict__.items() if k != "psf" or v} for e in estimators],
        "tau": getattr(patch, "TAU", None),
        "code_version": ds_graph.CODE_VERSION,
        "results_schema": rs.RESULTS_SCHEMA,
        "model": model_fingerprint(model),
    }
    if any(getattr(e, "psf", False) for e in estimators):
        # which measured sigmas are applied decides adaptive-psf's values
        from ctc_cad.tasks.psf import SIGMA_RANGE_MM

        params["psf_sigma_range_mm"] = list(SIGMA_RANGE_MM)
    return params


def _setting(value, key: str, default):
    """An explicit argument, else dask.config ``ctc_cad.<key>`` (env DASK_CTC_CAD__<KEY>), else default."""
    if value is not None:
        return value
    return dask.config.get(f"ctc_cad.{key}", default)


def _check_out(out, inputs, stores) -> None:
    """Refuse an --out that is an input store, lies inside one, or is a folder of input stores."""
    for store in stores:
        if is_within(out, store):
            raise UnsafePathError(f"--out {out} is inside the input store {store}; choose a separate folder")
    for item in inputs:
        item = location(item)
        if is_within(out, item) and is_within(item, out) and item.is_dir():
            raise UnsafePathError(f"--out {out} is the input folder {item}; choose a separate folder")
    check_reserved_names(out)


def check_cluster(scheduler: str, *, connect_timeout: float) -> None:
    """A known scheduler name and, for tcp:// or tls://, a Dask scheduler answering within
    ``connect_timeout`` s (one-line ValueError / SchedulerError); run before any store is read."""
    check_scheduler(scheduler)
    if "://" not in scheduler:
        return
    # a plain TCP connect first: distributed's own connect retries a refused port until the
    # timeout, a closed port should be reported at once
    hostport = scheduler.split("://", 1)[1].rstrip("/")
    host, _, port = hostport.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]") or hostport, int(port)), timeout=connect_timeout):
            pass
    except ValueError:
        raise ValueError(f"scheduler address {scheduler!r} has no port; use tcp://HOST:PORT") from None
    except OSError as exc:
        reason = "no answer" if isinstance(exc, TimeoutError) else (exc.strerror or type(exc).__name__)
        raise SchedulerError(f"cannot reach the scheduler at {scheduler}: {reason}") from None
    probe_scheduler(scheduler, timeout=connect_timeout)


def _store_key(store, index: int) -> str:
    """Status key of a store whose dataset id is not known (yet): its folder name if safe."""
    name = store.name.removesuffix(".zarr")
    try:
        return check_dataset_id(name)
    except ValueError:
        return f"invalid-name-{index}"


def _graph_size_check(attrs: dict, chunk_mm: float | None, *, bytes_per_voxel: float, memory_limit) -> None:
    """Refuse, before any graph is built, a dataset whose task graph or mesh task cannot fit."""
    shape = np.asarray(attrs["shape"], dtype=np.float64)
    spacing = np.asarray(attrs["spacing"], dtype=np.float64)
    edge = ds_graph.DEFAULT_CHUNK_MM if chunk_mm is None else float(chunk_mm)
    n_boxes = float(np.prod(np.maximum(1.0, np.ceil((shape - 1) * spacing / edge))))
    if n_boxes > MAX_MESH_CHUNKS:
        raise ValueError(
            f"extent {np.round((shape - 1) * spacing).tolist()} mm in {edge:g} mm chunks makes {n_boxes:.3g} "
            f"mesh chunks (at most {MAX_MESH_CHUNKS}); raise --chunk-mm"
        )
    need = float(np.prod(shape)) * bytes_per_voxel
    if memory_limit and need > memory_limit:
        raise ValueError(
            f"its mesh task needs about {need / 2**30:.1f} GiB ({bytes_per_voxel:g} bytes a voxel), "
            f"more than the {memory_limit / 2**30:.1f} GiB a task may use (--memory-limit, --workers)"
        )


# long only by its numpydoc docstring (under 70 lines of code)
def run_cohort(
    inputs,
    out,
    *,
    methods,
    scheduler="threads",
    workers=None,
    chunk_mm=None,
    performance_report=None,
    force=False,
    progress=True,
    max_voxels=None,
    memory_limit=None,
    connect_timeout=None,
    worker_timeout=None,
    task_timeout=None,
    model="default",
) -> dict:
    """Run every dataset in one graph; write results, summary.json and report.html.

    Datasets already complete with the same input fingerprint, parameters and untouched result
    files are skipped; failed, missing or changed ones are (re)computed. A failing dataset
    (unsafe id, damaged or oversized store, failed task) is recorded in summary.json with a
    one-line error and never stops the others. Nothing is written outside ``out`` and nothing in
    it is replaced unless ctc-cad wrote it (docs/robustness.md).

    ``max_voxels``, ``memory_limit`` (bytes per worker), ``connect_timeout`` and
    ``worker_timeout`` (seconds) default to dask.config ``ctc_cad.max-voxels``,
    ``ctc_cad.memory-limit``, ``ctc_cad.connect-timeout``, ``ctc_cad.worker-timeout``;
    ``task_timeout`` (seconds, default none) to ``ctc_cad.task-timeout``: a task past it fails
    its dataset instead of holding up the run.
    ``model`` (a validated classifier dict, see ``tasks.classifier``; ``"default"``, the
    default: the shipped model, as ``ctc-cad run``; None: no model) fills candidates.csv's
    ``score`` and ``detected``.

    ``inputs`` and ``out`` may be fsspec URLs (``s3://bucket/cohort/``, docs/storage.md): stores
    are read through zarr's FsspecStore, results written through fsspec with ``complete.json``
    last; credentials come from the environment or fsspec's config only. A remote back end's
    exceptions (unreachable endpoint, refused credentials) propagate; the CLI shows them as one
    line (``storage.location.remote_errors``).

    Raises
    ------
    UnsafePathError
        ``out`` is, or lies inside, an input store, or is an input folder.
    ctc_cad.storage.results.ResultsBusyError
        Another run holds ``out``'s lock.
    """
    t_start = time.perf_counter()
    # every argument and the scheduler first: a typo or an unreachable cluster costs seconds,
    # not the time to open and hash every store
    estimators = parse_methods(methods) if isinstance(methods, str) else list(methods)
    if isinstance(model, str):  # "default", "none" or a model file, as on the command line
        from .classify import read_model

        model = read_model(model)
    connect_timeout = float(_setting(connect_timeout, "connect-timeout", DEFAULT_CONNECT_TIMEOUT))
    check_cluster(scheduler, connect_timeout=connect_timeout)
    max_voxels = int(_setting(max_voxels, "max-voxels", DEFAULT_MAX_VOXELS))
    memory_limit = parse_memory_limit(_setting(memory_limit, "memory-limit", None), workers, scheduler)
    named = rs.find_stores_named(inputs)
    out = location(out)
    _check_out(out, inputs, [s for s, _ in named])
    out.mkdir(parents=True, exist_ok=True)
    with rs.results_lock(out):
        rs.clean_temporaries(out)  # with the lock held: no other run's temporaries exist
        return _run_locked(
            named,
            out,
            estimators,
            t_start=t_start,
            scheduler=scheduler,
            workers=workers,
            chunk_mm=chunk_mm,
            performance_report=performance_report,
            force=force,
            progress=progress,
            max_voxels=max_voxels,
            memory_limit=memory_limit,
            connect_timeout=connect_timeout,
            worker_timeout=float(_setting(worker_timeout, "worker-timeout", DEFAULT_WORKER_TIMEOUT)),
            task_timeout=_setting(task_timeout, "task-timeout", None),
            model=model,
        )


def _run_locked(
    named,
    out,
    estimators,
    *,
    t_start,
    scheduler,
    workers,
    chunk_mm,
    performance_report,
    force,
    progress,
    max_voxels,
    memory_limit,
    connect_timeout,
    worker_timeout,
    task_timeout,
    model,
) -> dict:
    """``run_cohort`` with ``out``'s lock held: plan every store, compute, summarise, report."""
    params = run_parameters(estimators, chunk_mm, model)
    status, truth, where, todo, graphs = _plan_stores(
        named,
        out,
        estimators,
        params=params,
        force=force,
        max_voxels=max_voxels,
        graph_options={
            "chunk_mm": chunk_mm,
            "memory_limit": memory_limit,
            "workers": workers,
            "scheduler": scheduler,
            "model": model,
            "task_timeout": task_timeout,
        },
    )
    graphs = _finish_graphs(graphs, todo, status, out)
    log.info(
        "%d datasets: %d to compute, %d already complete",
        len(named),
        len(todo),
        sum(s["status"] == "skipped" for s in status.values()),
    )
    results = (
        compute_all(
            graphs,
            scheduler=scheduler,
            workers=workers,
            performance_report=performance_report,
            progress=progress,
            memory_limit=memory_limit,
            connect_timeout=connect_timeout,
            worker_timeout=worker_timeout,
        )
        if graphs
        else []
    )
    _collect_results(todo, results, status, truth)
    _print_failures_and_warnings(status)
    return _write_summary(
        out, status, estimators, params=params, scheduler=scheduler, t_start=t_start, stores=where
    )


def _plan_stores(
    named,
    out,
    estimators,
    *,
    params,
    force,
    max_voxels,
    graph_options: dict,
) -> tuple[dict[str, dict], dict[str, object], dict[str, Path], list, list]:
    """Open, verify and plan every store: skipped (current results), to compute (its graph, not
    yet finished) or failed (a one-line error), never stopping at one bad store.

    Returns ``(status, truth, where, todo, graphs)``: status by dataset id (skipped and failed so
    far), ground truth of the datasets to compute, each dataset id's store path, the
    ``(dataset_id, store, rel)`` to compute and their graphs, in the same order.
    ``graph_options`` are ``_dataset_graph``'s keyword arguments after ``record``.
    """
    pfp = rs.params_fingerprint(params)
    status: dict[str, dict] = {}
    truth: dict[str, object] = {}
    claimed: dict[str, str] = {}  # dataset id -> the store that has it (failed ones too)
    where: dict[str, Path] = {}  # dataset id -> its store's path (never written: the report reads CT)
    todo, graphs = [], []
    for index, (store, rel) in enumerate(named):
        key, stage = _store_key(store, index), "open"
        try:
            attrs = read_attrs(store)
            dataset_id = check_dataset_id(
                attrs.get("dataset_id") or store.name.removesuffix(".zarr"), what="dataset id"
            )
            key = dataset_id
            ddir = _claim_dataset(
                dataset_id, store, rel, index, out, named, status=status, claimed=claimed, where=where
            )
            # one read of the store's files for both its check and its fingerprint
            fingerprint = verify_store(store, max_voxels=max_voxels, fingerprint=True)["fingerprint"]
            done = None if force else rs.results_current(ddir, fingerprint=fingerprint, params_fp=pfp)
            if done is not None:
                status[dataset_id] = {  # the id is claimed: no other entry can hold it
                    "status": "skipped",
                    "store": rel,
                    "record": done,
                    "_truth": attrs.get("ground_truth"),
                }
                continue
            stage = "graph"
            graphs.append(
                _dataset_graph(
                    store,
                    ddir,
                    attrs,
                    estimators,
                    record={
                        "dataset_id": dataset_id,
                        "store": rel,
                        "fingerprint": fingerprint,
                        "params_fingerprint": pfp,
                        "params": params,
                        "patient_id": attrs.get("patient_id"),
                        "position": attrs.get("position"),
                    },
                    **graph_options,
                )
            )
            todo.append((dataset_id, store, rel))
            truth[dataset_id] = attrs.get("ground_truth")
        except Exception as exc:  # noqa: BLE001 - a bad input is that dataset's failure only
            taken = key in status or claimed.get(key, rel) != rel
            status[key if not taken else f"{key}-{index}"] = _failed(stage, one_line(exc), store, rel)
    return status, truth, where, todo, graphs


def _dataset_graph(
    store, ddir, attrs, estimators, *, record, chunk_mm, memory_limit, workers, scheduler, model, task_timeout
) -> Delayed:
    """One dataset's graph, unfinished (``_finish_graphs`` adds the match task, which needs the
    other position); ValueError first if its graph or mesh task could not fit (``_graph_size_check``)."""
    _graph_size_check(
        attrs,
        chunk_mm,
        bytes_per_voxel=MESH_BYTES_PER_VOXEL,
        memory_limit=task_memory_budget(memory_limit, workers, scheduler),
    )
    return ds_graph.dataset_graph(
        store,
        ddir,
        estimators,
        chunk_mm=chunk_mm,
        record=record,
        model=model,
        task_timeout=task_timeout,
        finish=False,
        slab_tasks=slab_tasks(scheduler),
    )


def slab_tasks(scheduler: str) -> bool:
    """Whether a run's mesh stage runs as parallel slab tasks: with the threads (and
    synchronous) schedulers, where the tasks share one process. On worker processes and
    clusters each dataset's mesh stage stays one task: cohorts keep the workers busy with
    datasets there, and the slabs' intermediate results would travel between processes (the
    58-dataset cohort on two worker processes took more system time with slab tasks;
    BENCHMARKS.md, "The mesh stage as slab tasks")."""
    return scheduler in ("threads", "synchronous")


def _claim_dataset(dataset_id, store, rel, index, out, named, *, status, claimed, where) -> Path:
    """Claim ``dataset_id`` for the store at ``rel`` (filling ``claimed`` and ``where``) and return
    its results folder; ValueError or UnsafePathError if the id or that folder is unusable."""
    if dataset_id.lower() in RESERVED_RESULT_NAMES:
        raise ValueError(f"dataset id {dataset_id!r} is a name the run writes in --out")
    if dataset_id in claimed:
        raise ValueError(f"dataset id {dataset_id!r} appears twice (also {claimed[dataset_id]})")
    claimed[dataset_id] = rel
    where[dataset_id] = store
    if dataset_id in status:  # an earlier failure keyed by its folder name gives way
        status[f"{dataset_id}-{len(named) + index}"] = status.pop(dataset_id)
    ddir = rs.dataset_results_dir(out, dataset_id)
    for other, _ in named:
        if overlaps(ddir, other):
            raise UnsafePathError(f"results folder {dataset_id} would overlap the input store {other.name}")
    return ddir


def _collect_results(todo: list, results: list, status: dict, truth: dict) -> None:
    """Enter each computed dataset's outcome in ``status``: complete, or failed with its stage."""
    for (dataset_id, store, rel), res in zip(todo, results, strict=True):
        if isinstance(res, ds_graph.Failure):
            # a failed dataset leaves no folder (results are written atomically); an older
            # complete result of it, if any, stays as it was
            status[dataset_id] = _failed(res.stage, res.error, store, rel, where=res.where, detail=res.detail)
        elif isinstance(res, Exception):
            status[dataset_id] = _failed("scheduler", one_line(res), store, rel)
        else:
            status[dataset_id] = {
                "status": "complete",
                "store": rel,
                "record": res,
                "_truth": truth[dataset_id],
            }


def _print_failures_and_warnings(status: dict) -> None:
    """One stderr line per failed dataset, then the acquisition warnings (the first few)."""
    warned, uncorrected = [], []
    for dataset_id, st in sorted(status.items()):
        if st["status"] == "failed":
            label = f"{st['stage']} ({st['where']})" if st.get("where") else st["stage"]
            print(f"ctc-cad: dataset {dataset_id} failed at {label}: {st['error']}", file=sys.stderr)
        elif st["status"] in ("complete", "skipped"):
            rec = st.get("record") or {}
            if rec.get("warnings"):
                warned.append((dataset_id, rec["warnings"]))
            if rec.get("psf_note"):
                uncorrected.append((dataset_id, rec["psf_note"]))
    # adaptive-psf without a measurable blur: its results are adaptive's, and say so
    _warn_first(
        [f"dataset {d}: {note}" for d, note in uncorrected],
        "without a measured PSF sigma (summary.json, psf_note)",
    )
    # outside CTC acquisition guidance: the results stand, but say so (a line a dataset, the
    # first few only: a cohort of short test segments would otherwise bury the rest)
    _warn_first(
        [f"dataset {d} outside CTC guidance: {'; '.join(ws)}" for d, ws in warned],
        "outside CTC guidance (summary.json, acquisition_warnings)",
    )


def _warn_first(lines: list, more: str) -> None:
    """The first MAX_WARNED_SHOWN warning lines on stderr, then how many more there are."""
    for line in lines[:MAX_WARNED_SHOWN]:
        print(f"ctc-cad: warning: {line}", file=sys.stderr)
    if len(lines) > MAX_WARNED_SHOWN:
        print(f"ctc-cad: warning: {len(lines) - MAX_WARNED_SHOWN} more dataset(s) {more}", file=sys.stderr)


def _write_summary(out, status: dict, estimators, *, params, scheduler, t_start, stores) -> dict:
    """Evaluate, write summary.json, then the report (a failed report is noted in summary.json)."""
    summary = evaluate_results(out, status, estimators)
    summary["wall_seconds"] = time.perf_counter() - t_start
    # a rerun's wall time covers only what it computed: name the datasets it reused, whose stage
    # times (from their complete.json) are in timing_seconds with the others'
    summary["skipped"] = sorted(k for k, st in status.items() if st["status"] == "skipped")
    summary["results_seconds"] = float(sum(summary["timing_seconds"].values()))
    summary["scheduler"] = scheduler if "://" not in scheduler else scheduler.split("://")[0] + "://"
    summary["params"] = params
    rs.write_json(out / "summary.json", summary)
    try:
        _write_report(out, summary, stores=stores)
    except Exception as exc:  # noqa: BLE001 - the numbers are in summary.json either way
        print(f"ctc-cad: report not written: {one_line(exc)}", file=sys.stderr)
        summary["report"] = {"status": "failed", "stage": "report", "error": one_line(exc)}
        rs.write_json(out / "summary.json", summary)
    return summary


def _write_report(out, summary, *, stores=None) -> None:
    """report.html and its pages; for a remote ``out`` built on local disk from the files the report
    reads (records, candidates, meshes, curvature tables) and uploaded (storage.results)."""
    from .report import write_report

    if not isinstance(out, RemotePath):
        write_report(out, summary, stores=stores)
        return
    done = [d for d, e in summary["datasets"].items() if e.get("status") in ("complete", "skipped")]
    with tempfile.TemporaryDirectory(prefix="ctc-cad-report-") as stage:
        for dataset_id in done:
            rs.fetch_for_report(out / dataset_id, Path(stage) / dataset_id)
        write_report(Path(stage), summary, stores=stores)
        rs.publish_report(Path(stage), out, skip=set(summary["datasets"]))


def _finish_graphs(graphs: list, todo: list, status: dict, out: Path) -> list:
    """Each dataset's graph finished with its partner, the patient's other position: that one's
    candidates task when it is computed in this run too, else what its finished results hold
    (its completion record's centreline and its candidates.csv), else none."""
    from .classify import match_inputs, pair_datasets

    info = {
        d: (g["record"].get("patient_id") or d, g["record"].get("position"))
        for (d, _, _), g in zip(todo, graphs, strict=True)
    }
    for d, st in status.items():
        if st["status"] == "skipped":
            info[d] = (st["record"].get("patient_id") or d, st["record"].get("position"))
    pairs = pair_datasets(info)
    computed = {d: g for (d, _, _), g in zip(todo, graphs, strict=True)}
    done = []
    for (d, _, _), g in zip(todo, graphs, strict=True):
        p = pairs.get(d)
        partner = None
        if p in computed:
            partner = ds_graph.candidates_of(computed[p])
        elif p is not None:
            try:
                rows = rs.read_csv(rs.dataset_results_dir(out, p) / rs.CANDIDATES)
                partner = match_inputs(rows, status[p]["record"].get("centreline"))
            except (OSError, ValueError, KeyError, csv.Error):  # unreadable: unmatched, not failed
                partner = None
        done.append(ds_graph.finish_graph(g, partner=partner))
    return done


def _failed(stage: str, error: str, store, rel: str, *, where: str = "", detail: str = "") -> dict:
    """A failure entry; the store's path in the message (and traceback) is replaced by its name
    relative to the input."""
    for form in sorted({str(store), str(store.resolve()), str(store.absolute())}, key=len, reverse=True):
        error = error.replace(form, rel)
        detail = detail.replace(form, rel)
    return {
        "status": "failed",
        "stage": stage,
        "where": where,
        "error": error,
        "traceback": detail,
        "store": rel,
    }


def evaluate_results(out, status, estimators) -> dict:
    """Cohort figures per method from the completed datasets' candidates and ground truth."""
    from ctc_cad.tasks.candidates import is_paper_rule
    from ctc_cad.tasks.evaluation import cohort_metrics

    tables: dict[str, dict] = {e.name: {} for e in estimators}
    truths = {}
    timing: dict[str, float] = {}
    datasets = {}
    marks: dict[str, dict] = {}
    marked: set[tuple[str, str]] = set()
    for dataset_id, st in sorted(status.items()):
        entry = {k: v for k, v in st.items() if not k.startswith("_") and k != "record"}
        if st["status"] in ("complete", "skipped"):
            rec = st["record"]
            try:
                rows = rs.read_csv(out / dataset_id / rs.CANDIDATES)
            except (OSError, ValueError, csv.Error) as exc:  # removed or damaged since it was written
                datasets[dataset_id] = _failed("evaluate", one_line(exc), location(out), location(out).name)
                continue
            entry["n_vertices"] = rec.get("n_vertices")
            entry["warnings"] = list(rec.get("warnings") or [])
            if rec.get("psf_note"):
                entry["psf_note"] = rec["psf_note"]
            entry["lumen"] = (rec.get("lumen") or {}).get("summary", "")
            entry["timing"] = rec.get("timing", {})
            for k, v in rec.get("timing", {}).items():
                timing[k] = timing.get(k, 0.0) + float(v)
            # the truth read when the store was opened: the store may be gone by now
            gt = st.get("_truth") or {}
            truths[dataset_id] = {
                "patient_id": rec.get("patient_id") or dataset_id,
                "position": rec.get("position"),
                "polyps": gt.get("polyps", []) if isinstance(gt, dict) else [],
            }
            for e in estimators:
                # the paper's figures: its filter's rows only (not the cap rule's)
                sel = [r for r in rows if r["method"] == e.name and is_paper_rule(r)]
                tables[e.name][dataset_id] = {
                    "n_vertices": np.array([int(r["n_vertices"]) for r in sel], dtype=np.int64),
                    "area_mm2": np.array([float(r.get("area_mm2") or "nan") for r in sel]),
                    "polyp_id": [r["polyp_id"] for r in sel],
                    "fp_source": [r.get("fp_source", "") for r in sel],
                    "score": np.array([float(r.get("score") or "nan") for r in sel]),
                }
            # the detector's marks (a model of several estimators: each spot once, at its first row)
            first = [r for r in rows if r.get("mark") and r["mark"] == r["candidate_id"]]
            marks[dataset_id] = {
                "polyp_id": [r["polyp_id"] for r in first],
                "score": [float(r["score"]) for r in first],
            }
            marked |= {(r["method"], r.get("rule") or "paper") for r in rows if r.get("mark")}
        datasets[dataset_id] = entry
    methods = {}
    froc: dict[str, dict] = {}
    if truths:
        for e in estimators:
            methods[e.name] = cohort_metrics(tables[e.name], truths)
            froc[e.name] = _froc_entries(tables[e.name], truths)
        if len(marked) > 1:  # a model of several estimators or rules: the marks' own FROC
            from ctc_cad.tasks.evaluation import froc_summary

            froc[DETECTOR] = {"score": froc_summary(marks, truths, score="score")}
    return {
        "froc": froc,
        "datasets": datasets,
        "methods": methods,
        "timing_seconds": timing,
        "n_datasets": len(status),
        "n_failed": sum(d["status"] == "failed" for d in datasets.values()),
        # datasets outside CTC acquisition guidance (storage.ingest.acquisition_warnings)
        "acquisition_warnings": {k: d["warnings"] for k, d in datasets.items() if d.get("warnings")},
    }


# summary.json's froc key of the marks of a model of several estimators (tasks.classifier.score_marks)
DETECTOR = "detector"


def _froc_entries(tables, truths) -> dict:
    """FROC of the paper's size filter (score = cluster vertices) and, where candidates were
    scored, of the classifier (score = its probability), with bootstrap intervals."""
    from ctc_cad.tasks.evaluation import froc_summary

    out = {"n_vertices": froc_summary(tables, truths, score="n_vertices")}
    if any(np.isfinite(t["score"]).any() for t in tables.values()):
        out["score"] = froc_summary(tables, truths, score="score")
    return out


def run_demo(out, *, patients=4, methods=None, scheduler="processes", workers=None, **run_options) -> Path:
    """Make a small synthetic cohort if absent and run every method on it."""
    from .synth import synth_cohort

    out = Path(out)
    # the cluster and the options before the cohort is made (minutes at paper scale)
    check_cluster(
        scheduler,
        connect_timeout=float(
            _setting(run_options.get("connect_timeout"), "connect-timeout", DEFAULT_CONNECT_TIMEOUT)
        ),
    )
    parse_memory_limit(_setting(run_options.get("memory_limit"), "memory-limit", None), workers, scheduler)
    data = out / "data"
    if not data.exists() or not any(data.glob("*.zarr")):
        print(f"making a synthetic cohort of {patients} patients in {data}", file=sys.stderr)
        synth_cohort(data, patients=patients, seed=2005, scale="test")
    estimators = methods or parse_methods(PAPER_METHODS)
    results = out / "results"
    run_cohort([data], results, methods=estimators, scheduler=scheduler, workers=workers, **run_options)
    return results / "report.html"
