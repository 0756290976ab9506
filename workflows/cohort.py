"""The cohort run (``ctc-cad run``) and the demo (``ctc-cad demo``)."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import read_attrs
from ctc_cad.tasks.methods import PAPER_METHODS, parse_methods

from . import dataset as ds_graph
from .schedulers import compute_all

log = logging.getLogger("ctc_cad")


def run_parameters(estimators, chunk_mm=None, model=None) -> dict:
    """Everything that changes a dataset's results (chunk size does not, by design)."""
    from ctc_cad.tasks import patch

    from .classify import model_fingerprint

    return {
        "estimators": [e.__dict__ for e in estimators],
        "tau": getattr(patch, "TAU", None),
        "code_version": ds_graph.CODE_VERSION,
        "results_schema": rs.RESULTS_SCHEMA,
        "model": model_fingerprint(model),
    }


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
    model=None,
) -> dict:
    """Run every dataset in one graph; write results, summary.json and report.html.

    Datasets already complete with the same input fingerprint and parameters are skipped;
    failed, missing or changed ones are (re)computed. A failing dataset is recorded in
    summary.json and never stops the others. ``model`` (a validated classifier dict, see
    ``tasks.classifier``) fills candidates.csv's ``score`` and ``detected``.
    """
    t_start = time.perf_counter()
    estimators = parse_methods(methods) if isinstance(methods, str) else list(methods)
    stores = rs.find_stores(inputs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rs.clean_temporaries(out)
    params = run_parameters(estimators, chunk_mm, model)
    pfp = rs.params_fingerprint(params)

    status: dict[str, dict] = {}
    todo, graphs = [], []
    for store in stores:
        key = store.name.removesuffix(".zarr")
        try:
            attrs = read_attrs(store)
            dataset_id = str(attrs.get("dataset_id") or key)
            if dataset_id in status:
                raise ValueError(
                    f"dataset id {dataset_id!r} appears twice (also {status[dataset_id]['store']})"
                )
            fingerprint = rs.store_fingerprint(store)
        except Exception as exc:  # noqa: BLE001 - a bad input is that dataset's failure only
            status[key] = {"status": "failed", "stage": "open", "error": _one_line(exc), "store": str(store)}
            continue
        ddir = out / dataset_id
        done = rs.read_completion(ddir)
        if (
            not force
            and done
            and done.get("fingerprint") == fingerprint
            and done.get("params_fingerprint") == pfp
        ):
            status[dataset_id] = {"status": "skipped", "store": str(store), "record": done}
            continue
        record = {
            "dataset_id": dataset_id,
            "store": str(store.resolve()),
            "fingerprint": fingerprint,
            "params_fingerprint": pfp,
            "params": params,
            "patient_id": attrs.get("patient_id"),
            "position": attrs.get("position"),
        }
        try:
            graphs.append(
                ds_graph.dataset_graph(store, ddir, estimators, chunk_mm=chunk_mm, record=record, model=model)
            )
            todo.append((dataset_id, store))
        except Exception as exc:  # noqa: BLE001
            status[dataset_id] = {
                "status": "failed",
                "stage": "graph",
                "error": _one_line(exc),
                "store": str(store),
            }

    log.info(
        "%d datasets: %d to compute, %d already complete",
        len(stores),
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
        )
        if graphs
        else []
    )
    for (dataset_id, store), res in zip(todo, results, strict=True):
        if isinstance(res, ds_graph.Failure):
            rs.remove_incomplete(out / dataset_id)
            status[dataset_id] = {
                "status": "failed",
                "stage": res.stage,
                "where": res.where,
                "error": res.error,
                "traceback": res.detail,
                "store": str(store),
            }
            print(f"ctc-cad: dataset {dataset_id} failed at {res.label}: {res.error}", file=sys.stderr)
        elif isinstance(res, Exception):
            status[dataset_id] = {
                "status": "failed",
                "stage": "scheduler",
                "error": _one_line(res),
                "store": str(store),
            }
        else:
            status[dataset_id] = {"status": "complete", "store": str(store), "record": res}

    summary = evaluate_results(out, status, estimators)
    summary["wall_seconds"] = time.perf_counter() - t_start
    summary["scheduler"] = scheduler
    summary["params"] = params
    rs.write_json(out / "summary.json", summary)
    try:
        from .report import write_report

        write_report(out, summary)
    except Exception as exc:  # noqa: BLE001 - the numbers are in summary.json either way
        print(f"ctc-cad: report not written: {_one_line(exc)}", file=sys.stderr)
        summary["report"] = {"status": "failed", "stage": "report", "error": _one_line(exc)}
        rs.write_json(out / "summary.json", summary)
    return summary


def _one_line(exc) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"


def evaluate_results(out, status, estimators) -> dict:
    """Cohort figures per method from the completed datasets' candidates and ground truth."""
    from ctc_cad.tasks.evaluation import cohort_metrics

    tables: dict[str, dict] = {e.name: {} for e in estimators}
    truths = {}
    timing: dict[str, float] = {}
    datasets = {}
    for dataset_id, st in sorted(status.items()):
        entry = {k: v for k, v in st.items() if k != "record"}
        if st["status"] in ("complete", "skipped"):
            rec = st["record"]
            entry["n_vertices"] = rec.get("n_vertices")
            entry["timing"] = rec.get("timing", {})
            for k, v in rec.get("timing", {}).items():
                timing[k] = timing.get(k, 0.0) + float(v)
            try:
                gt = read_attrs(st["store"]).get("ground_truth") or {}
            except Exception:  # noqa: BLE001 - store moved since the run: no truth, still counted
                gt = {}
            truths[dataset_id] = {
                "patient_id": rec.get("patient_id") or dataset_id,
                "position": rec.get("position"),
                "polyps": gt.get("polyps", []) if isinstance(gt, dict) else [],
            }
            rows = rs.read_csv(out / dataset_id / rs.CANDIDATES)
            for e in estimators:
                sel = [r for r in rows if r["method"] == e.name]
                tables[e.name][dataset_id] = {
                    "n_vertices": np.array([int(r["n_vertices"]) for r in sel], dtype=np.int64),
                    "area_mm2": np.array([float(r.get("area_mm2") or "nan") for r in sel]),
                    "polyp_id": [r["polyp_id"] for r in sel],
                    "fp_source": [r.get("fp_source", "") for r in sel],
                    "score": np.array([float(r.get("score") or "nan") for r in sel]),
                }
        datasets[dataset_id] = entry
    methods = {}
    froc: dict[str, dict] = {}
    if truths:
        for e in estimators:
            methods[e.name] = cohort_metrics(tables[e.name], truths)
            froc[e.name] = _froc_entries(tables[e.name], truths)
    return {
        "froc": froc,
        "datasets": datasets,
        "methods": methods,
        "timing_seconds": timing,
        "n_datasets": len(status),
        "n_failed": sum(s["status"] == "failed" for s in status.values()),
    }


def _froc_entries(tables, truths) -> dict:
    """FROC of the paper's size filter (score = cluster vertices) and, where candidates were
    scored, of the classifier (score = its probability), with bootstrap intervals."""
    from ctc_cad.tasks.evaluation import froc_summary

    out = {"n_vertices": froc_summary(tables, truths, score="n_vertices")}
    if any(np.isfinite(t["score"]).any() for t in tables.values()):
        out["score"] = froc_summary(tables, truths, score="score")
    return out


def run_demo(out, *, patients=4, methods=None, scheduler="processes", workers=None) -> Path:
    """Make a small synthetic cohort if absent and run every method on it."""
    from .synth import synth_cohort

    out = Path(out)
    data = out / "data"
    if not data.exists() or not any(data.glob("*.zarr")):
        print(f"making a synthetic cohort of {patients} patients in {data}", file=sys.stderr)
        synth_cohort(data, patients=patients, seed=2005, scale="test")
    estimators = methods or parse_methods(PAPER_METHODS)
    results = out / "results"
    run_cohort([data], results, methods=estimators, scheduler=scheduler, workers=workers)
    return results / "report.html"
