"""Arguments and the scheduler are checked before any store is read (issue 12): a bad option or an
unreachable cluster is one line, a non-zero exit and a few seconds, and no store is opened."""

from __future__ import annotations

import time

import pytest
from hostile_helpers import closed_port

from ctc_cad.workflows import cohort
from ctc_cad.workflows.cli import main


@pytest.fixture
def no_store_may_be_read(tmp_path, monkeypatch):
    """A folder that looks like a cohort, and store readers that fail the test if called."""
    data = tmp_path / "data"
    (data / "S1.zarr").mkdir(parents=True)
    (data / "S1.zarr" / "zarr.json").write_text("{}")
    touched: list[str] = []

    def forbidden(name):
        def f(*args, **kwargs):
            touched.append(name)
            raise AssertionError(f"{name} called before the arguments were checked")

        return f

    for name in ("read_attrs", "verify_store"):
        monkeypatch.setattr(cohort, name, forbidden(name))
    for name in ("find_stores_named", "store_fingerprint", "results_current"):
        monkeypatch.setattr(cohort.rs, name, forbidden(f"rs.{name}"))
    import ctc_cad.workflows.synth as synth

    monkeypatch.setattr(synth, "synth_cohort", forbidden("synth_cohort"))
    return data, touched


def _one_line_error(capsys, argv):
    t0 = time.monotonic()
    rc = main(argv)
    took = time.monotonic() - t0
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert rc != 0, argv
    assert len(err) == 1 and err[0].startswith("ctc-cad: error: "), err
    assert cap.out == ""
    return err[0], took


def _exit_code(capsys, argv):
    try:
        return _one_line_error(capsys, argv)
    except SystemExit as exc:  # argparse: exit status 2 after its (one-line) message
        assert exc.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("ctc-cad: error: "), err
        return err[0], 0.0


@pytest.mark.parametrize(
    "extra, expect",
    [
        (["--methods", "kernel,bogus"], "unknown estimator 'bogus'"),
        (["--methods", "spline@-3"], "--methods"),
        (["--model", "missing-model.json"], "does not exist"),
        (["--scheduler", "thread"], "unknown scheduler 'thread'"),
        (["--scheduler", "tcp://"], "unknown scheduler"),
        (["--memory-limit", "lots"], "lots"),
        (["--workers", "0"], "--workers"),
        (["--connect-timeout", "-1"], "--connect-timeout"),
    ],
)
def test_bad_run_arguments_are_one_line_before_any_store_is_read(
    no_store_may_be_read, tmp_path, capsys, extra, expect
):
    data, touched = no_store_may_be_read
    line, took = _exit_code(capsys, ["run", str(data), "--out", str(tmp_path / "out"), *extra])
    assert expect in line and took < 5
    assert touched == [] and not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["closed", "silent"])
def test_unreachable_scheduler_is_one_line_within_5_s_and_no_store_is_read(
    no_store_may_be_read, tmp_path, capsys, silent_port, kind
):
    data, touched = no_store_may_be_read
    port = closed_port() if kind == "closed" else silent_port
    argv = ["run", str(data), "--out", str(tmp_path / "out"), "--scheduler", f"tcp://127.0.0.1:{port}"]
    # the silent one waits for the default connect timeout (5 s) less a margin, given explicitly
    line, took = _one_line_error(capsys, argv + (["--connect-timeout", "3"] if kind == "silent" else []))
    assert f"127.0.0.1:{port}" in line and took < 5, (line, took)
    assert touched == [] and not (tmp_path / "out").exists()


def test_demo_checks_the_scheduler_before_making_the_cohort(no_store_may_be_read, tmp_path, capsys):
    _, touched = no_store_may_be_read
    port = closed_port()
    line, took = _one_line_error(
        capsys, ["demo", "--out", str(tmp_path / "demo"), "--scheduler", f"tcp://127.0.0.1:{port}"]
    )
    assert "cannot reach the scheduler" in line and took < 5
    line, _ = _one_line_error(capsys, ["demo", "--out", str(tmp_path / "demo"), "--scheduler", "nope"])
    assert "unknown scheduler 'nope'" in line
    line, _ = _one_line_error(capsys, ["demo", "--out", str(tmp_path / "demo"), "--model", "nowhere.json"])
    assert "model nowhere.json does not exist" in line
    assert touched == [] and not (tmp_path / "demo").exists()


@pytest.mark.slow
def test_demo_prints_its_closing_summary_and_shows_the_froc(tmp_path, capsys):
    """`ctc-cad demo` is a run: the same closing lines, and its report carries the FROC curve."""
    import json

    argv = ["demo", "--out", str(tmp_path / "demo"), "--patients", "1", "--methods", "kernel"]
    assert main([*argv, "--scheduler", "synchronous", "-q"]) == 0
    out = capsys.readouterr().out.splitlines()
    results = tmp_path / "demo" / "results"
    assert out[0] == "2 datasets: 2 computed, 0 skipped (already complete), 0 failed"
    assert out[-1] == f"report: {(results / 'report.html').resolve()}"
    summary = json.loads((results / "summary.json").read_text())
    page = (results / "report.html").read_text()
    assert summary["methods"]["kernel"]["total"] > 0  # the demo's seed gives patient 1 polyps
    assert any(line.startswith("kernel: ") and "polyps" in line for line in out)
    assert 'alt="FROC: per-polyp sensitivity' in page and "bootstrap 95 % interval" in page


def test_run_defaults_to_the_blur_corrected_adaptive_estimator():
    """``run`` without ``--methods``: the paper's kernel and two-stage and the project's
    ``adaptive-psf`` (docs/curvature.md); the uncorrected ``adaptive`` only when named."""
    from ctc_cad.workflows.cli import build_parser

    args = build_parser().parse_args(["run", "S1.zarr", "--out", "out"])
    assert [e.name for e in args.methods] == ["kernel", "two-stage", "adaptive-psf"]
    assert [e.psf for e in args.methods] == [False, False, True]
    named = build_parser().parse_args(["run", "S1.zarr", "--out", "out", "--methods", "adaptive"])
    assert [(e.name, e.psf) for e in named.methods] == [("adaptive", False)]


def test_a_process_imports_its_run_first_and_freezes_a_callers_does_not(monkeypatch, tmp_path):
    """``ctc-cad`` as its own process imports a run's modules with the cyclic collector paused
    and freezes them (workflows.schedulers.preload_run_modules); ``main`` called by a process
    that goes on (this test) leaves its collector alone."""
    import gc
    import importlib
    import sys

    from ctc_cad.workflows import cli, schedulers

    gc.collect()
    frozen = gc.get_freeze_count()
    missing = tmp_path / "missing.zarr"
    assert cli.main(["-q", "run", str(missing), "--out", str(tmp_path / "o")]) == 2
    assert gc.get_freeze_count() == frozen and gc.isenabled()
    paused = []
    real = importlib.import_module

    def spy(name, *args):
        if name in schedulers.RUN_MODULES:
            paused.append(not gc.isenabled())
        return real(name, *args)

    monkeypatch.setattr(importlib, "import_module", spy)
    try:
        assert cli.main(["-q", "run", str(missing), "--out", str(tmp_path / "o")], own_process=True) == 2
        assert len(paused) >= len(schedulers.RUN_MODULES) and all(paused)
        assert all(name in sys.modules for name in schedulers.RUN_MODULES)
        assert gc.isenabled() and gc.get_freeze_count() > frozen
        # another command: no preload, but the freeze before its end all the same
        paused.clear()
        gc.unfreeze()
        bad = tmp_path / "not_a_dicom_dir"
        assert cli.main(["-q", "ingest", str(bad), str(tmp_path / "i.zarr")], own_process=True) != 0
        assert not paused and gc.get_freeze_count() > 0
        # a module that fails to import is its task's to report, not the preload's; a collector
        # the caller had turned off stays off
        gc.disable()
        schedulers.preload_run_modules(("json", "no_such_module_of_ctc_cad"))
        assert not gc.isenabled()
    finally:
        gc.enable()
        gc.unfreeze()
