"""The ``ctc-cad`` command line (public contract: README.md, "Command line")."""

from __future__ import annotations

import argparse
import gc
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from ctc_cad.storage.location import is_url, location, remote_errors
from ctc_cad.storage.results import ResultsBusyError
from ctc_cad.tasks.methods import DEFAULT_METHODS, parse_methods
from ctc_cad.workflows.schedulers import (
    SchedulerError,
    no_numpy_hugepages,
    preload_run_modules,
    single_threaded_blas,
)
from ctc_cad.workflows.train import (
    DEFAULT_FP_CONFIDENCE,
    DEFAULT_TRAIN_KIND,
    DEFAULT_TRAIN_METHODS,
    DEFAULT_TRAIN_RULES,
)

log = logging.getLogger("ctc_cad")
MAX_NAMED = 8  # skipped datasets named in the closing summary; summary.json lists all


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be at least 1")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text} must be a positive number")
    return value


def _where(text: str) -> Path | str:
    """A local path, or an fsspec URL kept as text (``Path`` would fold ``s3://`` to ``s3:/``)."""
    return text if is_url(text) else Path(text)


def _methods(text: str):
    try:
        return parse_methods(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_verbosity(p: argparse.ArgumentParser, *, default) -> None:
    # on the subcommands with SUPPRESS, so `ctc-cad -v run ...` and `ctc-cad run ... -v` both work
    # and a subcommand that is not given the flag keeps the top level's value
    g = p.add_mutually_exclusive_group()
    g.add_argument("-v", "--verbose", action="store_true", default=default, help="log progress details")
    g.add_argument("-q", "--quiet", action="store_true", default=default, help="no progress bar and no log")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage block would bury the message; --help has it)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"ctc-cad: error: {message.strip().splitlines()[0]} (see {self.prog} --help)\n")


# the object ``add_subparsers`` returns; each ``_add_*_parser`` adds one subcommand to it
_Subparsers = argparse._SubParsersAction


def build_parser() -> argparse.ArgumentParser:
    """The ``ctc-cad`` parser: global options, then one subparser per command (help order)."""
    parser = _Parser(
        prog="ctc-cad",
        description="Colonic polyp candidates in CT colonography by surface curvature "
        "(Huang, Summers & Hara 2005), as a Dask dataflow.",
    )
    _add_verbosity(parser, default=False)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    _add_ingest_parser(sub)
    _add_synth_parser(sub)
    _add_run_parser(sub)
    _add_train_parser(sub)
    _add_demo_parser(sub)
    for subparser in sub.choices.values():
        _add_verbosity(subparser, default=argparse.SUPPRESS)
    return parser


def _add_ingest_parser(sub: _Subparsers) -> None:
    """The ``ingest`` subcommand: one CT volume -> one dataset store."""
    p = sub.add_parser(
        "ingest",
        help="DICOM series folder, NIfTI or .npy -> one zarr dataset store",
        description="Ingest one CT volume into a zarr v3 store (OME-Zarr 0.5 metadata).",
    )
    p.add_argument("input", type=Path, help="DICOM series folder, .nii/.nii.gz file or .npy array")
    p.add_argument(
        "store", type=_where, help="output store, e.g. case01_supine.zarr or s3://bucket/cohort/case01.zarr"
    )
    p.add_argument(
        "--spacing",
        type=float,
        nargs=3,
        metavar=("DZ", "DY", "DX"),
        help="voxel spacing in mm (required for .npy)",
    )
    p.add_argument("--id", dest="dataset_id", help="dataset id (default: derived from a salted hash)")
    p.add_argument("--patient-id", help="pseudonymous patient id (default: salted hash of PatientID)")
    p.add_argument(
        "--position",
        choices=["supine", "prone", "unknown"],
        default=None,
        help="patient position (default: from DICOM PatientPosition, else unknown)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing ctc-cad store")
    p.add_argument(
        "--series", metavar="UID", help="SeriesInstanceUID to take from a folder with several series"
    )
    p.add_argument(
        "--max-gib",
        type=float,
        default=None,
        help="refuse inputs whose pixel data decompress to more than this (default $CTC_CAD_MAX_GIB, else 2)",
    )
    p.add_argument(
        "--remap-uids", action="store_true", help="store keyed replacements of the DICOM UIDs, not the UIDs"
    )


def _add_synth_parser(sub: _Subparsers) -> None:
    """The ``synth`` subcommand: a seeded synthetic cohort with ground truth."""
    p = sub.add_parser(
        "synth",
        help="make a synthetic CTC cohort with ground truth",
        description="Make a seeded synthetic CTC cohort: supine and prone datasets per patient.",
    )
    p.add_argument(
        "out_dir", type=_where, help="folder to write into: a path or an fsspec URL (s3://bucket/cohort/)"
    )
    p.add_argument("--patients", type=_positive_int, default=29, help="number of patients (default 29)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--scale",
        choices=["test", "paper"],
        default="test",
        help="test: small volumes made in well under a second; paper: 512x512x300-450",
    )
    p.add_argument(
        "--slice-mm",
        type=float,
        default=None,
        help="slice spacing of every dataset in mm (0.5-3.0; default: seeded, 1.0-1.5)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing stores")
    p.add_argument(
        "--stress",
        action="store_true",
        help="the stress variant: stool without air pockets, at the polyps' HU, less tagged",
    )


def _add_run_parser(sub: _Subparsers) -> None:
    """The ``run`` subcommand: the cohort workflow on dataset stores."""
    p = sub.add_parser(
        "run",
        help="run the cohort workflow on dataset stores",
        description="Curvature, candidates and evaluation for every dataset, in one Dask graph.",
    )
    p.add_argument(
        "inputs",
        nargs="+",
        type=_where,
        metavar="INPUT",
        help="dataset stores (.zarr) or folders of them: paths or fsspec URLs (s3://bucket/cohort/)",
    )
    p.add_argument("--out", required=True, type=_where, help="results folder: a path or an fsspec URL")
    p.add_argument(
        "--methods",
        type=_methods,
        default=parse_methods(DEFAULT_METHODS),
        help=f"comma-separated estimators (default {DEFAULT_METHODS}); "
        "kernel, paraboloid, quadratic, spline[@R], two-stage[@R1/R2], two-stage-spline[@R1/R2], "
        "adaptive[@RMAX] (the project's own), adaptive-psf[@RMAX] (the same with the scan's blur "
        "undone), normal-fit@R",
    )
    _add_scheduler_options(p)
    p.add_argument(
        "--chunk-mm",
        type=float,
        default=None,
        help="mesh chunks per dataset = cells of a grid of this edge over the volume, at most 16; "
        "the chunks are balanced by vertex count (default 100 mm; results do not depend on it)",
    )
    p.add_argument(
        "--performance-report",
        type=Path,
        default=None,
        help="write Dask's HTML performance report here (distributed schedulers)",
    )
    p.add_argument("--force", action="store_true", help="recompute datasets that are already complete")
    p.add_argument(
        "--max-voxels",
        type=_positive_int,
        default=None,
        help="refuse stores declaring more voxels than this (default 2**30; dask.config ctc_cad.max-voxels)",
    )
    _add_model_option(p)


def _add_train_parser(sub: _Subparsers) -> None:
    """The ``train`` subcommand: fit the candidate classifier on stores with ground truth."""
    p = sub.add_parser(
        "train",
        help="train the candidate classifier on stores with ground truth",
        description="Run the workflow on training stores (synthetic ground truth, or --truth), fit "
        "the classifier with patient-level cross-validation and write it as JSON.",
    )
    p.add_argument(
        "inputs",
        nargs="+",
        type=str,  # as given: storage.location reads paths, file:// and other fsspec URLs
        metavar="COHORT",
        help="dataset stores (.zarr) or folders of them: paths or fsspec URLs (file://, s3://)",
    )
    p.add_argument("--out", required=True, type=Path, help="model file to write (JSON)")
    p.add_argument(
        "--results",
        type=Path,
        default=None,
        help="results folder of the training run (default: MODEL.results beside --out; reused)",
    )
    p.add_argument(
        "--truth",
        type=Path,
        default=None,
        help="CSV of polyps: dataset_id, patient_id, polyp_id, z, y, x (mm, volume frame), diameter_mm",
    )
    p.add_argument(
        "--method",
        default=DEFAULT_TRAIN_METHODS,
        help="estimator whose candidates train the model, or several comma separated: one model of "
        f"their candidates together, merged into marks (default {DEFAULT_TRAIN_METHODS})",
    )
    p.add_argument(
        "--rules",
        default=",".join(DEFAULT_TRAIN_RULES),
        help="candidate rules trained on, comma separated: paper (the paper's filter) and cap (the "
        f"cap rule: flat lesions, polyps on folds) (default {','.join(DEFAULT_TRAIN_RULES)})",
    )
    p.add_argument(
        "--kind",
        choices=["logistic", "gradient-boosting"],
        default=DEFAULT_TRAIN_KIND,
        help=f"model (default {DEFAULT_TRAIN_KIND})",
    )
    p.add_argument(
        "--fp-confidence",
        type=float,
        default=DEFAULT_FP_CONFIDENCE,
        help="operating point with a margin: the lowest threshold whose per-patient bootstrap "
        "quantile at this level of the cross-validated false positives per dataset is at most "
        f"--fp-target (0 = no margin; default {DEFAULT_FP_CONFIDENCE})",
    )
    p.add_argument(
        "--fp-target",
        type=float,
        default=3.0,
        help="operating point: the lowest threshold with at most this many false positives per "
        "dataset in cross-validation (default 3; see --fp-confidence)",
    )
    _add_scheduler_options(p)


def _add_demo_parser(sub: _Subparsers) -> None:
    """The ``demo`` subcommand: synthetic cohort + full run on a local cluster."""
    p = sub.add_parser(
        "demo",
        help="synthetic cohort + full run on a local cluster with the dashboard",
        description="Make a small synthetic cohort (if absent), run every stage on a local "
        "Dask cluster with the dashboard, and print where the report is.",
    )
    p.add_argument(
        "--out", type=Path, default=Path("ctc-cad-demo"), help="demo folder (default ./ctc-cad-demo)"
    )
    p.add_argument(
        "--patients", type=_positive_int, default=4, help="patients in the demo cohort (default 4)"
    )
    p.add_argument(
        "--methods",
        type=_methods,
        default=None,
        help="estimators (default: kernel and the paper's four two-stage variants)",
    )
    _add_model_option(p)
    _add_scheduler_options(p, default="processes")


# run and demo score candidates with the same model by default (demo is a run)
DEFAULT_MODEL_SPEC = "default"


def _add_model_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        default=DEFAULT_MODEL_SPEC,
        help="candidate classifier: 'default' (the shipped model), a model JSON file from 'ctc-cad "
        f"train', or 'none' (no score; the paper's size filter only); default {DEFAULT_MODEL_SPEC}",
    )


def _add_scheduler_options(p: argparse.ArgumentParser, default: str = "threads") -> None:
    p.add_argument(
        "--scheduler",
        default=default,
        help=f"threads, synchronous, processes (a local cluster with the dashboard) "
        f"or tcp://HOST:PORT of an existing cluster (default {default})",
    )
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        help="workers (threads or processes; default: the machine's cores)",
    )
    p.add_argument(
        "--memory-limit",
        default=None,
        help="memory a worker may use, e.g. 4GiB (default: 80%% of the machine shared among the "
        "local workers; dask.config ctc_cad.memory-limit)",
    )
    p.add_argument(
        "--connect-timeout",
        type=_positive_float,
        default=None,
        help="seconds to reach a tcp:// scheduler (default 5; dask.config ctc_cad.connect-timeout)",
    )
    p.add_argument(
        "--worker-timeout",
        type=_positive_float,
        default=None,
        help="seconds a cluster may have no workers (default 10; dask.config ctc_cad.worker-timeout)",
    )
    p.add_argument(
        "--task-timeout",
        type=_positive_float,
        default=None,
        help="seconds a task may run before its dataset fails (default none; dask.config ctc_cad.task-timeout)",
    )


def _progress_line(verb: str, quiet: bool) -> Callable[[int, int, Path, float], None] | None:
    """A ``progress(done, total, path, seconds)`` printing one line per dataset to stderr, or None."""
    if quiet:
        return None

    def line(done: int, total: int, path: Path, seconds: float) -> None:
        print(f"{verb} {done}/{total} {Path(path).name} {seconds:.1f} s", file=sys.stderr, flush=True)

    return line


def _cmd_ingest(args) -> int:
    from ctc_cad.storage.ingest import acquisition_warnings
    from ctc_cad.storage.volume import read_attrs
    from ctc_cad.workflows.ingest import ingest

    options = dict(
        spacing=args.spacing,
        dataset_id=args.dataset_id,
        patient_id=args.patient_id,
        position=args.position or "unknown",
        series=args.series,
        max_gib=args.max_gib,
        remap_uids=args.remap_uids,
        progress=_progress_line("ingest", args.quiet),
    )
    if not is_url(args.store):
        out = ingest(args.input, args.store, overwrite=args.overwrite, **options)
    else:  # written on local disk (TMPDIR) under the same name, then uploaded, root zarr.json last
        import tempfile

        from ctc_cad.storage.volume import publish_store

        target = location(args.store)
        with tempfile.TemporaryDirectory(prefix="ctc-cad-ingest-") as stage:
            made = ingest(args.input, Path(stage) / target.name, **options)
            out = publish_store(made, target, overwrite=args.overwrite)
    for warning in acquisition_warnings(read_attrs(out)):
        print(f"ctc-cad: warning: {warning}", file=sys.stderr)
    print(out)
    return 0


def _cmd_synth(args) -> int:
    import tempfile

    from ctc_cad.storage.volume import publish_store
    from ctc_cad.workflows.synth import synth_cohort

    options = dict(
        patients=args.patients,
        seed=args.seed,
        scale=args.scale,
        slice_mm=args.slice_mm,
        stress=args.stress,
        progress=_progress_line("synth", args.quiet),
    )
    if not is_url(args.out_dir):
        paths = synth_cohort(args.out_dir, overwrite=args.overwrite, **options)
    else:  # rendered on local disk (TMPDIR), each store uploaded with its root zarr.json last
        with tempfile.TemporaryDirectory(prefix="ctc-cad-synth-") as stage:
            made = synth_cohort(stage, **options)
            paths = [
                publish_store(p, location(args.out_dir) / p.name, overwrite=args.overwrite) for p in made
            ]
    print(f"{len(paths)} datasets in {args.out_dir}")
    return 0


def closing_summary(summary: dict) -> list[str]:
    """What a run did, in a few lines: datasets done, skipped (named) and failed, and per method the
    sensitivity and false positives per dataset at the paper's largest N where truth exists."""
    states = [s.get("status") for s in summary.get("datasets", {}).values()]
    lines = [
        f"{len(states)} datasets: {states.count('complete')} computed, {states.count('skipped')} skipped "
        f"(already complete), {states.count('failed')} failed"
    ]
    skipped = sorted(k for k, s in summary.get("datasets", {}).items() if s.get("status") == "skipped")
    if skipped:
        shown = ", ".join(skipped[:MAX_NAMED]) + (
            f" and {len(skipped) - MAX_NAMED} more" if len(skipped) > MAX_NAMED else ""
        )
        lines.append(f"skipped (results kept, timing from their complete.json): {shown}")
    for name, m in sorted(summary.get("methods", {}).items()):
        n, found, fp = (list(m.get(key, [])) for key in ("n", "found", "fp_per_dataset"))
        total = int(m.get("total") or 0)
        if not total or not n:
            continue  # no ground truth
        k = len(n) - 1  # the largest N of the sweep (the paper's 16)
        lines.append(
            f"{name}: {int(found[k])}/{total} polyps ({100.0 * found[k] / total:.1f} %) "
            f"at {float(fp[k]):.1f} false positives per dataset (N = {int(n[k])})"
        )
    return lines


def _cmd_run(args) -> int:
    from ctc_cad.workflows.classify import read_model
    from ctc_cad.workflows.cohort import run_cohort

    summary = run_cohort(
        args.inputs,
        args.out,
        methods=args.methods,
        scheduler=args.scheduler,
        workers=args.workers,
        chunk_mm=args.chunk_mm,
        performance_report=args.performance_report,
        force=args.force,
        max_voxels=args.max_voxels,
        **_cluster_options(args),
        model=read_model(args.model),
        progress=not args.quiet,
    )
    failed = [d for d, s in summary["datasets"].items() if s["status"] == "failed"]
    for line in closing_summary(summary):
        print(line)
    print(f"report: {(location(args.out) / 'report.html').resolve()}")
    if failed:
        print(
            f"ctc-cad: {len(failed)} dataset(s) failed: {', '.join(failed)} (see summary.json)",
            file=sys.stderr,
        )
        return 1
    if summary.get("report", {}).get("status") == "failed":
        print("ctc-cad: the results are complete but report.html was not written", file=sys.stderr)
        return 1
    return 0


def _cluster_options(args) -> dict:
    return {
        "memory_limit": args.memory_limit,
        "connect_timeout": args.connect_timeout,
        "worker_timeout": args.worker_timeout,
        "task_timeout": args.task_timeout,
    }


def _cmd_train(args) -> int:
    from ctc_cad.workflows.train import train_command

    report = train_command(
        args.inputs,
        args.out,
        results=args.results,
        truth=args.truth,
        method=args.method,
        kind=args.kind,
        fp_target=args.fp_target,
        fp_confidence=args.fp_confidence or None,
        rules=tuple(r.strip() for r in args.rules.split(",") if r.strip()),
        scheduler=args.scheduler,
        workers=args.workers,
    )
    print(report)
    return 0


def _cmd_demo(args) -> int:
    from ctc_cad.workflows.classify import read_model
    from ctc_cad.workflows.cohort import run_demo

    model = read_model(args.model)  # before the cohort is made: a bad path costs nothing
    report = run_demo(
        args.out,
        patients=args.patients,
        methods=args.methods,
        scheduler=args.scheduler,
        workers=args.workers,
        **_cluster_options(args),
        progress=not args.quiet,
        model=model,
    )
    # the same closing lines as run: what was computed, and the detection figures
    for line in closing_summary(json.loads((report.parent / "summary.json").read_text())):
        print(line)
    print(f"report: {report.resolve()}")
    return 0


def main(argv: list[str] | None = None, *, own_process: bool = False) -> int:
    """``ctc-cad`` with the arguments ``argv`` (default ``sys.argv[1:]``); the exit status.

    ``own_process``: the call is the whole process (the ``ctc-cad`` command, :func:`command`):
    a run's modules are imported first, out of the cyclic garbage collector's way, and what is
    left when it ends is not walked again at exit (workflows.schedulers.preload_run_modules;
    objects still in uncollected cycles then get no finalizer at exit, which the results, closed
    and renamed explicitly, never rely on).
    A caller that goes on living (a test, a notebook) keeps its collector as it is.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _main(args, own_process)
    finally:
        if own_process:
            gc.freeze()  # the interpreter's last full pass would walk every object for nothing


def command() -> int:
    """The ``ctc-cad`` console script: :func:`main` as the whole process."""
    return main(own_process=True)


def _main(args, own_process: bool) -> int:
    # the tasks' large temporaries fault in faster in small pages, and the scheduler's threads
    # are the parallelism: no BLAS threads on top of them (workflows.schedulers)
    no_numpy_hugepages()
    single_threaded_blas()
    logging.basicConfig(
        level=logging.INFO if args.verbose else (logging.ERROR if args.quiet else logging.WARNING),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    handler = {
        "ingest": _cmd_ingest,
        "synth": _cmd_synth,
        "run": _cmd_run,
        "train": _cmd_train,
        "demo": _cmd_demo,
    }[args.command]
    try:
        if own_process and args.command in ("run", "demo", "train"):
            preload_run_modules()  # their modules at once, out of the collector's way (schedulers)
        # a remote store's back end error (unreachable endpoint, refused credentials): one line
        with remote_errors():
            return handler(args)
    except KeyboardInterrupt:
        print("ctc-cad: interrupted; completed datasets are kept", file=sys.stderr)
        return 130
    except (
        ValueError,
        FileNotFoundError,
        FileExistsError,
        NotADirectoryError,
        PermissionError,
        SchedulerError,
        ResultsBusyError,
    ) as exc:
        # One line, no traceback: bad input is the user's to fix, not a crash.
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"ctc-cad: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(command())
