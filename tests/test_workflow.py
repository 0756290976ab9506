"""The cohort workflow on small synthetic data: chunk/scheduler invariance, equality with the
unchunked computation, failure isolation, reruns, and a real distributed cluster."""

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import open_volume, read_attrs, write_volume
from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.pipeline import surface_curvature
from ctc_cad.workflows import dataset as ds_graph
from ctc_cad.workflows.cli import main as cli_main
from ctc_cad.workflows.cohort import run_cohort

METHODS = "kernel,two-stage"


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    from ctc_cad.workflows.synth import synth_cohort

    root = tmp_path_factory.mktemp("cohort")
    paths = synth_cohort(root / "data", patients=2, seed=11, scale="test")
    return root, sorted(Path(p) for p in paths)


@pytest.fixture(scope="module")
def reference_run(cohort):
    root, stores = cohort
    out = root / "ref"
    summary = run_cohort(
        [root / "data"], out, methods=METHODS, scheduler="synchronous", chunk_mm=1e4, progress=False
    )
    return out, summary


def _same_candidates(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for k in (
            "candidate_id",
            "method",
            "n_vertices",
            "polyp_id",
            "fp_source",
            "voxel_z",
            "voxel_y",
            "voxel_x",
        ):
            assert ra[k] == rb[k]
        for k in ("z", "y", "x", "mean_H", "mean_SI", "area_mm2", "lps_x", "lps_y", "lps_z"):
            assert float(ra[k]) == pytest.approx(float(rb[k]), rel=1e-9, abs=1e-12)


def _curv(out, dataset_id):
    with xr.open_zarr(out / dataset_id / "curvature.zarr") as ds:
        return ds.load()


def test_results_layout_and_schema(cohort, reference_run):
    root, stores = cohort
    out, summary = reference_run
    assert summary["n_failed"] == 0
    assert len(summary["datasets"]) == len(stores) == 4
    did = read_attrs(stores[0])["dataset_id"]
    ds = _curv(out, did)
    assert set(ds.sizes) == {"estimator", "vertex"}
    assert list(ds["estimator"].values) == ["kernel", "two-stage"]
    for v in ("z", "y", "x", "nz", "ny", "nx", "k1", "k2", "H", "K"):
        assert v in ds, v
    ok = np.isfinite(ds["k1"]) & np.isfinite(ds["k2"])
    assert bool((ds["k1"].where(ok) >= ds["k2"].where(ok) - 1e-12).all())
    n = np.stack([ds["nz"], ds["ny"], ds["nx"]], axis=1)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    n_rows = 0
    for store in stores:
        # a dataset may have no candidate at all (no polyp, nothing polyp-shaped): check each
        # table that has rows, and that the cohort has some
        sid = read_attrs(store)["dataset_id"]
        header = (out / sid / "candidates.csv").read_text().splitlines()[0].split(",")
        assert header == list(rs.CANDIDATE_COLUMNS)
        rows = rs.read_csv(out / sid / "candidates.csv")
        n_rows += len(rows)
        assert len({r["candidate_id"] for r in rows}) == len(rows)
        assert all(r["candidate_id"].startswith(f"{sid}-{r['method']}-") for r in rows)
        assert all(float(r["area_mm2"]) > 0 for r in rows)
        record = json.loads((out / sid / "complete.json").read_text())
        assert record["lumen"]["kept"] and record["lumen"]["summary"].startswith("lumen: ")
        assert isinstance(record["warnings"], list)
    assert n_rows > 0
    assert ds["near_boundary"].dtype == np.int8 and ds["n_samples"].dtype == np.int32
    assert "seeds" not in ds
    # viewer files; a synthetic store has no lps_affine: LPS is (x, y, z) of the volume frame
    import meshio

    m = meshio.read(out / did / "mesh.ply")
    np.testing.assert_allclose(m.points, np.stack([ds["x"], ds["y"], ds["z"]], axis=1))
    assert {"H_kernel", "K_two_stage", "SI_kernel", "candidate_two_stage"} <= set(m.point_data)
    assert (out / did / f"{did}.kernel.mrk.json").exists() and (out / did / "points.csv").exists()
    assert meshio.read(out / did / "mesh.vtk").point_data["H_kernel"].shape == (ds.sizes["vertex"],)
    assert not (out / did / "sr.dcm").exists()  # not DICOM: no SR, and the record says why
    assert rs.read_completion(out / did)["viewer_files"]["sr"] == "not a DICOM input"
    summary_file = json.loads((out / "summary.json").read_text())
    assert set(summary_file["methods"]) == {"kernel", "two-stage"}
    # test-scale phantoms are short segments with coarse pixels: outside CTC guidance, and said so
    warned = summary_file["acquisition_warnings"]
    assert set(warned) == {read_attrs(s)["dataset_id"] for s in stores}
    assert all(any("coverage" in w for w in ws) for ws in warned.values())
    assert all(summary_file["datasets"][k]["lumen"].startswith("lumen: ") for k in warned)
    assert (out / "report.html").exists()
    # the dataset pages read the CT from the stores the run was given (summary.json names them
    # only by folder name): the gallery is there wherever the command was run from
    pages = [p.read_text() for p in (out / "datasets").glob("*.html")]
    assert len(pages) == 4 and not any("input store is not readable" in p for p in pages)
    assert any("CT planes through the detected candidates" in p for p in pages)


def test_acquisition_warnings_are_printed_for_the_first_datasets(cohort, reference_run, capsys):
    root, stores = cohort
    out, _ = reference_run
    run_cohort([root / "data"], out, methods=METHODS, scheduler="synchronous", chunk_mm=1e4, progress=False)
    err = [line for line in capsys.readouterr().err.splitlines() if "outside CTC guidance" in line]
    # 4 test-scale datasets, all short segments: 3 named with their reasons, then a count
    assert len(err) == 4 and all("coverage" in line for line in err[:3])
    assert (
        err[3]
        == "ctc-cad: warning: 1 more dataset(s) outside CTC guidance (summary.json, acquisition_warnings)"
    )


def test_cli_rerun_says_what_it_did_and_takes_verbosity_anywhere(cohort, reference_run, capsys):
    from ctc_cad.workflows.cli import build_parser

    for argv in (["-v", "run", "x", "--out", "o"], ["run", "x", "--out", "o", "-v"]):
        args = build_parser().parse_args(argv)
        assert args.verbose and not args.quiet
    assert build_parser().parse_args(["run", "x", "--out", "o", "-q"]).quiet
    assert not build_parser().parse_args(["run", "x", "--out", "o"]).verbose
    root, stores = cohort
    out, summary = reference_run
    capsys.readouterr()
    rc = cli_main(
        ["run", str(root / "data"), "--out", str(out), "--methods", METHODS, "--chunk-mm", "1e4", "-q"]
    )
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "4 datasets: 0 computed, 4 skipped (already complete), 0 failed"
    ids = sorted(summary["datasets"])
    assert lines[1] == f"skipped (results kept, timing from their complete.json): {', '.join(ids)}"
    # the rerun keeps every dataset's stage times (read from its complete.json), not its own wall time
    rerun = json.loads((out / "summary.json").read_text())
    assert rerun["skipped"] == ids
    for did in ids:
        assert rerun["datasets"][did]["timing"] == rs.read_completion(out / did)["timing"]
    assert rerun["timing_seconds"] == pytest.approx(summary["timing_seconds"], rel=1e-12)
    total = sum(summary["timing_seconds"].values())
    assert rerun["results_seconds"] == pytest.approx(total, rel=1e-12)
    page = (out / "report.html").read_text()
    assert f"<td>skipped (already complete)</td><td>4: {', '.join(ids)}</td>" in page
    assert f"from each dataset&#39;s complete.json)</td><td>{total:.1f}</td>" in page
    assert f"<td>wall time of this run (s)</td><td>{rerun['wall_seconds']:.1f}</td>" in page
    for name in ("kernel", "two-stage"):
        m = summary["methods"][name]
        want = f"{name}: {m['found'][-1]}/{m['total']} polyps"
        assert any(line.startswith(want) and "(N = 16)" in line for line in lines), (want, lines)
    assert lines[-1] == f"report: {(out / 'report.html').resolve()}"


def test_equals_unchunked_computation(cohort, reference_run):
    root, stores = cohort
    out, _ = reference_run
    vol = open_volume(stores[0])
    ref = surface_curvature(
        vol.values, spacing=vol.attrs["spacing"], origin=vol.attrs["origin"], methods=METHODS
    )
    ds = _curv(out, vol.attrs["dataset_id"])
    np.testing.assert_allclose(np.stack([ds["z"], ds["y"], ds["x"]], axis=1), ref["verts"], atol=1e-12)
    for est in ("kernel", "two-stage"):
        for key in ("k1", "k2", "H", "K"):
            np.testing.assert_allclose(
                ds[key].sel(estimator=est).values, ref[est][key], rtol=1e-9, atol=1e-12, equal_nan=True
            )


@pytest.mark.parametrize(
    # about 110 x 137 x 137 mm volumes: 16 (the cap) and fewer balanced chunks against 1
    "scheduler,workers,chunk_mm",
    [("threads", 2, 25.0), ("threads", 1, 80.0), ("synchronous", None, 110.0)],
)
def test_independent_of_chunks_workers_scheduler(
    cohort, reference_run, tmp_path, scheduler, workers, chunk_mm
):
    root, stores = cohort
    ref_out, _ = reference_run
    out = tmp_path / "run"
    summary = run_cohort(
        stores[:2],
        out,
        methods=METHODS,
        scheduler=scheduler,
        workers=workers,
        chunk_mm=chunk_mm,
        progress=False,
    )
    assert summary["n_failed"] == 0
    for store in stores[:2]:
        did = read_attrs(store)["dataset_id"]
        # the count set at graph time from the volume's extent; 25 mm hits the cap
        expect = ds_graph.chunks_for(store, chunk_mm=chunk_mm)
        assert expect > 1 and (expect == meshchunks.MAX_CHUNKS) == (chunk_mm == 25.0)
        assert rs.read_completion(out / did)["n_chunks"] == expect
        assert rs.read_completion(ref_out / did)["n_chunks"] == 1
        a, b = _curv(ref_out, did), _curv(out, did)
        for key in ("k1", "k2", "H", "K"):
            np.testing.assert_allclose(a[key].values, b[key].values, rtol=1e-9, atol=1e-12, equal_nan=True)
        np.testing.assert_array_equal(a["near_boundary"].values, b["near_boundary"].values)
        _same_candidates(
            rs.read_csv(ref_out / did / "candidates.csv"), rs.read_csv(out / did / "candidates.csv")
        )


def test_failed_dataset_is_isolated_and_rerun_skips_and_redoes(cohort, tmp_path, capsys):
    root, stores = cohort
    data = tmp_path / "data"
    data.mkdir()
    for s in stores[:2]:
        shutil.copytree(s, data / s.name)
    # a store whose voxel chunks are gone: opening works, reading fails inside the graph
    broken = data / "PBAD_supine.zarr"
    shutil.copytree(stores[2], broken)
    attrs_file = broken / "zarr.json"
    meta = json.loads(attrs_file.read_text())
    meta["attributes"]["ctc_cad"]["dataset_id"] = "PBAD_supine"
    attrs_file.write_text(json.dumps(meta))
    chunks = [c for c in (broken / "0").rglob("*") if c.is_file() and c.name != "zarr.json"]
    assert chunks
    for chunk in chunks:
        chunk.write_bytes(b"garbage")
    out = tmp_path / "out"
    rc = cli_main(["run", str(data), "--out", str(out), "--methods", METHODS, "--scheduler", "threads"])
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    st = {k: v["status"] for k, v in summary["datasets"].items()}
    assert st["PBAD_supine"] == "failed" and summary["datasets"]["PBAD_supine"]["error"]
    good = [k for k in st if k != "PBAD_supine"]
    assert len(good) == 2 and all(st[k] == "complete" for k in good)
    assert not (out / "PBAD_supine").exists()
    assert (out / good[0] / "complete.json").exists()

    # rerun: completed datasets are skipped, the failed one is tried again
    mtime = (out / good[0] / "complete.json").stat().st_mtime_ns
    summary2 = run_cohort([data], out, methods=METHODS, progress=False)
    st2 = {k: v["status"] for k, v in summary2["datasets"].items()}
    assert st2[good[0]] == "skipped" and st2[good[1]] == "skipped" and st2["PBAD_supine"] == "failed"
    assert (out / good[0] / "complete.json").stat().st_mtime_ns == mtime

    # a changed input is redone, the unchanged one still skipped
    changed = data / stores[0].name
    vol = open_volume(changed)
    hu = vol.values.copy()
    hu[hu.shape[0] // 2] += 7
    attrs = read_attrs(changed)
    keep = {k: v for k, v in attrs.items() if k not in ("spacing", "origin", "shape")}
    write_volume(changed, hu, spacing=attrs["spacing"], origin=attrs["origin"], attrs=keep, overwrite=True)
    summary3 = run_cohort([data], out, methods=METHODS, progress=False)
    st3 = {k: v["status"] for k, v in summary3["datasets"].items()}
    assert st3[attrs["dataset_id"]] == "complete"
    other = [k for k in good if k != attrs["dataset_id"]][0]
    assert st3[other] == "skipped"
    # and changed parameters redo everything
    summary4 = run_cohort([data], out, methods="kernel", progress=False)
    assert all(v["status"] in ("complete", "failed") for v in summary4["datasets"].values())


def test_cli_bad_input_one_line_error(tmp_path, capsys):
    rc = cli_main(["run", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "does not exist" in err[0]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_real_distributed_cluster(cohort, reference_run, tmp_path):
    """A `dask scheduler` and two `dask worker` processes on loopback, `ctc-cad run` against it."""
    root, stores = cohort
    ref_out, _ = reference_run
    port = _free_port()
    bindir = Path(sys.executable).parent
    dask_cmd = [str(bindir / "dask")] if (bindir / "dask").exists() else [sys.executable, "-m", "dask"]
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    procs = [
        subprocess.Popen(
            dask_cmd + ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--dashboard-address", ":0"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
    ]
    try:
        for _ in range(2):
            procs.append(
                subprocess.Popen(
                    dask_cmd
                    + [
                        "worker",
                        f"tcp://127.0.0.1:{port}",
                        "--nthreads",
                        "1",
                        "--nworkers",
                        "1",
                        "--no-dashboard",
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    env=env,
                )
            )
        from distributed import Client

        deadline = time.time() + 60
        while True:
            try:
                with Client(f"tcp://127.0.0.1:{port}", timeout="5s") as c:
                    c.wait_for_workers(2, timeout=30)
                break
            except Exception:
                if time.time() > deadline:
                    raise
                time.sleep(1)
        out = tmp_path / "dist"
        exe = bindir / "ctc-cad"
        cmd = ([str(exe)] if exe.exists() else [sys.executable, "-m", "ctc_cad.workflows.cli"]) + [
            "run",
            str(stores[0]),
            str(stores[1]),
            "--out",
            str(out),
            "--methods",
            METHODS,
            "--scheduler",
            f"tcp://127.0.0.1:{port}",
            "--chunk-mm",
            "30",
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        for store in stores[:2]:
            did = read_attrs(store)["dataset_id"]
            a, b = _curv(ref_out, did), _curv(out, did)
            for key in ("k1", "k2", "H", "K"):
                np.testing.assert_allclose(
                    a[key].values, b[key].values, rtol=1e-9, atol=1e-12, equal_nan=True
                )
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.mark.slow
def test_killed_run_loses_nothing_completed(cohort, tmp_path):
    """A run killed mid-way keeps every completed dataset; the rerun skips them."""
    import signal

    root, stores = cohort
    out = tmp_path / "killed"
    bindir = Path(sys.executable).parent
    exe = bindir / "ctc-cad"
    cmd = ([str(exe)] if exe.exists() else [sys.executable, "-m", "ctc_cad.workflows.cli"]) + [
        "run",
        str(root / "data"),
        "--out",
        str(out),
        "--methods",
        METHODS,
        "--scheduler",
        "threads",
        "--workers",
        "1",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if list(out.glob("*/complete.json")):
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done = {p.parent.name: p.read_bytes() for p in out.glob("*/complete.json")}
    assert done, "the run was killed before any dataset completed"
    # nothing that looks complete is half-written: every dataset folder has its record
    for d in out.iterdir():
        if d.is_dir() and not d.name.startswith("."):
            assert (d / "complete.json").exists() and (d / "curvature.zarr").exists()
    summary = run_cohort([root / "data"], out, methods=METHODS, progress=False)
    st = {k: v["status"] for k, v in summary["datasets"].items()}
    for did, record in done.items():
        assert st[did] == "skipped"
        assert (out / did / "complete.json").read_bytes() == record
    assert all(s in ("skipped", "complete") for s in st.values()) and len(st) == 4
    assert not list(out.glob(".*tmp-*"))


@pytest.mark.slow
def test_local_cluster_run_shuts_down_without_a_traceback(tmp_path):
    """`--scheduler processes`: the workers are retired before the scheduler closes, so no
    worker logs a failed heartbeat (an ERROR with a traceback) after a successful run."""
    from ctc_cad.workflows.synth import synth_cohort

    synth_cohort(tmp_path / "data", patients=1, seed=2)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ctc_cad.workflows.cli",
            "run",
            str(tmp_path / "data"),
            "--out",
            str(tmp_path / "out"),
            "--methods",
            "kernel",
            "--scheduler",
            "processes",
            "--workers",
            "2",
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and " ERROR " not in proc.stderr, proc.stderr[-2000:]
    assert "2 datasets: 2 computed" in proc.stdout


def test_mesh_stage_as_slab_tasks_or_one_task_gives_the_same_surface(cohort, tmp_path, monkeypatch):
    """The threads scheduler gets the slab tasks, worker processes and clusters one mesh task
    per dataset (cohort.slab_tasks); the mesh task's surface is the same either way."""
    import dask

    from ctc_cad.tasks import blockmesh
    from ctc_cad.tasks.methods import parse_estimator
    from ctc_cad.workflows import cohort as cohort_mod

    root, stores = cohort
    assert cohort_mod.slab_tasks("threads") and cohort_mod.slab_tasks("synchronous")
    assert not cohort_mod.slab_tasks("processes") and not cohort_mod.slab_tasks("tcp://10.0.0.1:8786")
    monkeypatch.setattr(blockmesh, "slab_slices_for", lambda shape, **kw: 12)  # several slabs
    ests = [parse_estimator("adaptive-psf")]
    surfs, sigmas = [], []
    for slabs in (True, False):
        g = ds_graph.dataset_graph(stores[0], tmp_path / f"o{slabs}", ests, slab_tasks=slabs, finish=False)
        keys = [str(k) for k in dict(g["surf"].__dask_graph__())]
        assert any(k.startswith("mesh-slab-") for k in keys) == slabs
        assert sum(k.startswith("mesh-slab-") for k in keys) in ((0,) if not slabs else range(3, 100))
        # with slab tasks the sigma task reads the slabs' meshes, not the merged mesh: it runs
        # beside the merge
        psf_deps = {str(k) for k in dict(g["psf"].__dask_graph__())}
        assert (g["surf"].key in psf_deps) != slabs
        surf, psf = dask.compute(g["surf"], g["psf"], scheduler="threads", num_workers=2)
        surfs.append(surf)
        sigmas.append(psf)
    for k in ("verts", "faces", "normals", "colonic_tagged"):
        assert surfs[0][k].dtype == surfs[1][k].dtype and np.array_equal(surfs[0][k], surfs[1][k]), k
    assert json.dumps(surfs[0]["lumen"]) == json.dumps(surfs[1]["lumen"])
    # the same sigma to the last bit either way (and a measured one: the comparison means something)
    assert sigmas[0]["measured_mm"] is not None and sigmas[0]["note"] is None
    for k in ("sigma_mm", "measured_mm", "note"):
        assert sigmas[0][k] == sigmas[1][k], k
