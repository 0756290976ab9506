"""A failure injected at every stage of one dataset is reported with that stage, the task within
it, the original message and traceback; the other dataset completes; the exit status is 1."""

import json
from pathlib import Path

import numpy as np
import pytest

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import open_volume, read_attrs
from ctc_cad.tasks import blockmesh, meshchunks, pipeline
from ctc_cad.tasks import candidates as cand_mod
from ctc_cad.workflows import dataset as ds_mod
from ctc_cad.workflows import report as report_mod
from ctc_cad.workflows.cli import main as cli_main
from ctc_cad.workflows.guard import Failure, Guarded, find_failure

METHODS = "kernel,two-stage"
CHUNK_MM = 110.0  # 4-8 chunks on the test volumes


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    from ctc_cad.workflows.synth import synth_cohort

    root = tmp_path_factory.mktemp("fail")
    paths = sorted(Path(p) for p in synth_cohort(root / "data", patients=1, seed=5, scale="test"))
    target = paths[0]
    vol = open_volume(target)
    surf = pipeline.prepare_surface(vol.values, spacing=vol.attrs["spacing"], origin=vol.attrs["origin"])
    n = ds_mod.chunks_for(target, chunk_mm=CHUNK_MM)
    assert n >= 4  # several chunks, so "chunk i of n" names one of them
    owner = meshchunks.balanced_owner(surf["verts"], n)
    info = {
        "id": read_attrs(target)["dataset_id"],
        "other": read_attrs(paths[1])["dataset_id"],
        "origin": list(vol.attrs["origin"]),
        "shape": read_attrs(target)["shape"],
        "nv": len(surf["verts"]),
        "verts": surf["verts"],
        "owner": owner,
        "n": n,
    }
    return root, info


def _boom(stage):
    raise RuntimeError(f"injected {stage} fault\nsecond line")


def _inject(monkeypatch, stage, info):
    """Make one stage of the target dataset raise; return the expected (stage, where)."""
    nv = info["nv"]
    if stage == "mesh":  # the last slab's mesh task: the failure names that slab
        real_slab = blockmesh.slab_mesh

        def fake_slab(read, shape, z0, z1, seg, *, spacing, origin=(0.0, 0.0, 0.0), **kw):
            if list(origin) == info["origin"] and z1 == shape[0]:
                _boom(stage)
            return real_slab(read, shape, z0, z1, seg, spacing=spacing, origin=origin, **kw)

        monkeypatch.setattr(blockmesh, "slab_mesh", fake_slab)
        n = len(blockmesh.slab_plan(info["shape"]))
        return "mesh", f"slab {n} of {n}"
    if stage == "mesh:stats":  # the last slab's statistics task
        real_stats = blockmesh.slab_stats

        def fake_stats(read, shape, z0, z1, **kw):
            # read is the task's RegionReader.read: its store names the dataset
            if z1 == shape[0] and read.__self__.attrs["dataset_id"] == info["id"]:
                _boom(stage)
            return real_stats(read, shape, z0, z1, **kw)

        monkeypatch.setattr(blockmesh, "slab_stats", fake_stats)
        n = len(blockmesh.slab_plan(info["shape"]))
        return "mesh", f"statistics, slab {n} of {n}"
    if stage == "mesh:lumen":  # the one task that merges the slabs' statistics
        real_seg = blockmesh.segment

        def fake_seg(slabs, *, read, shape, spacing, origin=(0.0, 0.0, 0.0), **kw):
            if list(origin) == info["origin"]:
                _boom(stage)
            return real_seg(slabs, read=read, shape=shape, spacing=spacing, origin=origin, **kw)

        monkeypatch.setattr(blockmesh, "segment", fake_seg)
        return "mesh", "lumen"
    if stage == "split":
        real_owner = meshchunks.balanced_owner

        def fake_owner(verts, n_chunks):
            if len(verts) == nv:
                _boom(stage)
            return real_owner(verts, n_chunks)

        monkeypatch.setattr(meshchunks, "balanced_owner", fake_owner)
        return "split", ""
    if stage.startswith("curvature"):
        _, est_name, chunk = stage.split(":")
        own = info["verts"][info["owner"] == int(chunk)]
        real_est = pipeline.estimate

        def fake_est(mesh, estimator, *, seeds=None, **kw):  # the workflow passes a SurfaceMesh
            if estimator.name == est_name and seeds is not None and len(seeds) == len(own):
                if np.array_equal(mesh.verts[seeds], own):
                    _boom(stage)
            return real_est(mesh, estimator, seeds=seeds, **kw)

        monkeypatch.setattr(pipeline, "estimate", fake_est)
        return "curvature", f"{est_name}, chunk {int(chunk) + 1} of {info['n']}"
    if stage == "merge":
        real_merge = meshchunks.merge_chunk_values

        def fake_merge(n_vertices, ids, values, **kw):
            if n_vertices == nv:
                _boom(stage)
            return real_merge(n_vertices, ids, values, **kw)

        monkeypatch.setattr(meshchunks, "merge_chunk_values", fake_merge)
        return "merge", "kernel"  # the first estimator's merge is the first input found
    if stage == "candidates":
        real_find = cand_mod.find_candidates

        def fake_find(verts, *a, **kw):
            if len(verts) == nv:
                _boom(stage)
            return real_find(verts, *a, **kw)

        monkeypatch.setattr(cand_mod, "find_candidates", fake_find)
        return "candidates", ""
    if stage == "write":
        real_write = rs.write_dataset_results

        def fake_write(dataset_dir, **kw):
            if kw["record"]["dataset_id"] == info["id"]:
                _boom(stage)
            return real_write(dataset_dir, **kw)

        monkeypatch.setattr(rs, "write_dataset_results", fake_write)
        return "write", ""
    raise AssertionError(stage)


STAGES = [
    "mesh",
    "mesh:lumen",
    "split",
    "curvature:kernel:0",
    "curvature:two-stage:3",
    "merge",
    "candidates",
    "write",
]


@pytest.mark.parametrize("stage", STAGES)
def test_failure_at_each_stage_is_reported_as_itself(cohort, tmp_path, monkeypatch, capsys, stage):
    root, info = cohort
    want_stage, want_where = _inject(monkeypatch, stage, info)
    out = tmp_path / "out"
    rc = cli_main(
        ["run", str(root / "data"), "--out", str(out), "--methods", METHODS, "--chunk-mm", str(CHUNK_MM)]
    )
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    bad = summary["datasets"][info["id"]]
    assert bad["status"] == "failed"
    assert (bad["stage"], bad["where"]) == (want_stage, want_where)
    assert bad["error"] == f"RuntimeError: injected {stage} fault"
    assert "in _boom" in bad["traceback"] and "injected" in bad["traceback"]
    assert summary["n_failed"] == 1
    assert not (out / info["id"]).exists()
    good = summary["datasets"][info["other"]]
    assert good["status"] == "complete" and (out / info["other"] / "complete.json").exists()
    err = capsys.readouterr().err
    label = f"{want_stage} ({want_where})" if want_where else want_stage
    assert f"failed at {label}: RuntimeError: injected {stage} fault" in err


def test_coarse_cells_failure_fails_the_adaptive_dataset_only(cohort, tmp_path, monkeypatch, capsys):
    """The adaptive chunks' shared cells task (cells-<id>) failing names itself, and the other
    dataset of the run completes."""
    from ctc_cad.tasks import adaptive

    root, info = cohort
    real = adaptive.coarse_cells

    def fake_cells(verts, normals, faces, **kw):
        if len(verts) == info["nv"]:
            _boom("cells")
        return real(verts, normals, faces, **kw)

    monkeypatch.setattr(adaptive, "coarse_cells", fake_cells)
    _assert_one_failed(root, tmp_path / "out", "adaptive", info, ("curvature", "coarse cells"), "cells")
    assert "failed at curvature (coarse cells)" in capsys.readouterr().err


def _assert_one_failed(root, out, methods, info, want, stage):
    """A run of both datasets with ``methods``: the target failed at ``want`` (stage, where)
    with the injected error and left no results folder; the other completed."""
    args = ["run", str(root / "data"), "--out", str(out), "--methods", methods, "--chunk-mm", str(CHUNK_MM)]
    assert cli_main(args) == 1
    summary = json.loads((out / "summary.json").read_text())
    bad = summary["datasets"][info["id"]]
    assert (bad["status"], bad["stage"], bad["where"]) == ("failed", *want)
    assert bad["error"] == f"RuntimeError: injected {stage} fault"
    assert not (out / info["id"]).exists()
    assert summary["datasets"][info["other"]]["status"] == "complete"


@pytest.mark.parametrize("stage", ["mesh", "psf"])
def test_adaptive_psf_failures_name_their_stage(cohort, tmp_path, monkeypatch, capsys, stage):
    """With slab tasks the sigma task reads the slab meshes, beside the merge: a failed slab
    still fails the dataset as the mesh stage (the sigma task passes that Failure on), a
    failed sigma task as itself; the other dataset completes."""
    root, info = cohort
    if stage == "mesh":
        want = _inject(monkeypatch, "mesh", info)
    else:
        real = blockmesh.slab_surface_points

        def fake_points(blocks, plan, *, spacing, origin=(0.0, 0.0, 0.0), **kw):
            if list(origin) == info["origin"]:
                _boom(stage)
            return real(blocks, plan, spacing=spacing, origin=origin, **kw)

        monkeypatch.setattr(blockmesh, "slab_surface_points", fake_points)
        want = ("psf", "")
    _assert_one_failed(root, tmp_path / "out", "adaptive-psf", info, want, stage)
    assert f"failed at {want[0]}" in capsys.readouterr().err


def test_mesh_stage_in_one_task_fails_as_the_mesh_stage(cohort, monkeypatch):
    """On worker processes and clusters the mesh stage is one task (workflows.dataset.mesh_surface):
    a fault in any of its steps is a Failure of stage mesh with no step named."""
    root, info = cohort
    store = next(p for p in (root / "data").iterdir() if read_attrs(p)["dataset_id"] == info["id"])
    real_slab = blockmesh.slab_mesh

    def fake_slab(read, shape, z0, z1, seg, **kw):
        if z1 == shape[0]:
            _boom("mesh")
        return real_slab(read, shape, z0, z1, seg, **kw)

    monkeypatch.setattr(blockmesh, "slab_mesh", fake_slab)
    f = ds_mod.mesh_surface(str(store))
    assert isinstance(f, Failure) and (f.stage, f.where) == ("mesh", "")
    assert f.error == "RuntimeError: injected mesh fault" and "in _boom" in f.detail


def test_report_failure_is_in_summary_and_exit_status(cohort, tmp_path, monkeypatch, capsys):
    root, info = cohort

    def fake_report(*a, **kw):
        _boom("report")

    monkeypatch.setattr(report_mod, "write_report", fake_report)
    out = tmp_path / "out"
    rc = cli_main(
        ["run", str(root / "data"), "--out", str(out), "--methods", METHODS, "--chunk-mm", str(CHUNK_MM)]
    )
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_failed"] == 0
    assert summary["report"] == {
        "status": "failed",
        "stage": "report",
        "error": "RuntimeError: injected report fault",
    }
    assert all(d["status"] == "complete" for d in summary["datasets"].values())
    assert "report.html was not written" in capsys.readouterr().err


def test_find_failure_looks_inside_nested_containers():
    f = Failure("merge", "ValueError: x", "tb", "kernel")
    assert find_failure({"kernel": {"values": [1, (2, {"deep": f})]}}) is f
    assert find_failure({f: 1}) is f
    assert find_failure([np.zeros(3), {"a": {1, 2}}]) is None

    def needs_dict(d):
        return d["kernel"]["values"]  # would raise TypeError on a Failure

    task = Guarded(needs_dict, "candidates")
    assert task({"kernel": f}) is f  # the original failure, not a TypeError at "candidates"
    out = task({"kernel": {"values": 3}})
    assert out == 3
    err = Guarded(needs_dict, "candidates").at("chunk 2")({})
    assert isinstance(err, Failure) and err.stage == "candidates" and err.where == "chunk 2"
    assert err.error == "KeyError: 'kernel'" and "needs_dict" in err.detail
    assert err.label == "candidates (chunk 2)"


def _slow(x, gate):
    gate.wait(120)  # returns as soon as the test opens the gate
    return x * 2


def test_task_timeout_turns_a_hung_task_into_a_failure():
    import threading

    task = Guarded(_slow, "mesh").at("chunk 1 of 2")
    open_gate = threading.Event()
    open_gate.set()
    assert task.within(5.0)(3, open_gate) == 6  # finishes in time: its result
    shut = threading.Event()
    res = task.within(0.2)(3, shut)
    # it came back while the task was still blocked: the run does not wait for a hung task
    assert not shut.is_set()
    shut.set()
    assert isinstance(res, Failure) and (res.stage, res.where) == ("mesh", "chunk 1 of 2")
    assert res.error.startswith("TimeoutError: mesh (chunk 1 of 2) did not finish within 0.2 s")
    err = Guarded(_boom, "split").within(5.0)("split")
    assert isinstance(err, Failure) and err.error == "RuntimeError: injected split fault"
    with pytest.raises(ValueError, match="task timeout"):
        task.within(0.0)


def test_hung_stage_fails_its_dataset_and_the_run_goes_on(cohort, tmp_path, monkeypatch, capsys):
    import threading

    root, info = cohort
    real = blockmesh.segment
    gate = threading.Event()
    hung_calls = []

    def hung(slabs, *, read, shape, spacing, origin=(0.0, 0.0, 0.0), **kw):
        if list(origin) == info["origin"]:
            hung_calls.append(1)
            gate.wait(300)  # a stage that never returns, as far as the run can tell
        return real(slabs, read=read, shape=shape, spacing=spacing, origin=origin, **kw)

    monkeypatch.setattr(blockmesh, "segment", hung)
    out = tmp_path / "out"
    try:
        rc = cli_main(
            ["run", str(root / "data"), "--out", str(out), "--methods", "kernel", "--task-timeout", "10"]
        )
        # the run returned while the hung stage was still blocked
        assert hung_calls and not gate.is_set()
    finally:
        gate.set()
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    bad = summary["datasets"][info["id"]]
    assert bad["stage"] == "mesh" and "did not finish within 10 s" in bad["error"]
    assert summary["datasets"][info["other"]]["status"] == "complete"
    assert "failed at mesh (lumen): TimeoutError" in capsys.readouterr().err
