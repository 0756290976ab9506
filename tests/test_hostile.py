"""Hostile and damaged inputs on the run side (issue 9): nothing outside --out is touched, nothing
in it that ctc-cad did not write is replaced or deleted, corruption and missing chunks are caught
and named, declared sizes are bounded before allocation, no wait on a cluster is unbounded,
outputs carry no absolute paths, and two runs cannot share one --out.

Every run here uses two tiny sphere stores (tests/hostile_helpers.py) on the synchronous scheduler.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hostile_helpers import (
    METHODS,
    chunk_files,
    closed_port,
    copy_store,
    edit_attrs,
    make_cohort,
    snapshot,
    sphere_store,
    strip_integrity,
)

from ctc_cad.storage import results as rs
from ctc_cad.storage.atomic import MARKER, atomic_directory
from ctc_cad.storage.paths import RESERVED_RESULT_NAMES, check_dataset_id, inside
from ctc_cad.storage.volume import RegionReader, open_volume, read_attrs, read_region, verify_store
from ctc_cad.workflows import cohort
from ctc_cad.workflows.cli import main as cli_main
from ctc_cad.workflows.cohort import run_cohort
from ctc_cad.workflows.schedulers import SchedulerError, probe_scheduler

HEX = "0123456789abcdef" * 2


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """Two stores and a reference run of them, made once."""
    root = tmp_path_factory.mktemp("hostile")
    stores = make_cohort(root / "data")
    ref = root / "ref"
    summary = run_cohort([root / "data"], ref, methods=METHODS, scheduler="synchronous", progress=False)
    assert summary["n_failed"] == 0
    return root, stores, ref


@pytest.fixture
def work(pristine, tmp_path):
    """A private copy of the stores, an empty --out and a sibling 'victim' folder with a user's files."""
    _, stores, _ = pristine
    data = tmp_path / "data"
    data.mkdir()
    for s in stores:
        copy_store(s, data / s.name)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "notes.txt").write_text("the user's own file\n")
    (victim / "sub").mkdir()
    (victim / "sub" / "a.bin").write_bytes(os.urandom(64))
    return tmp_path, data, tmp_path / "out", victim


def run(inputs, out, **kw):
    kw.setdefault("methods", METHODS)
    kw.setdefault("scheduler", "synchronous")
    kw.setdefault("progress", False)
    return run_cohort([inputs] if not isinstance(inputs, list) else inputs, out, **kw)


def cli(args, capsys):
    rc = cli_main(args)
    err = [line for line in capsys.readouterr().err.strip().splitlines() if line]
    return rc, err


def status(summary):
    return {k: v["status"] for k, v in summary["datasets"].items()}


def same_results(a: Path, b: Path):
    ra, rb = rs.read_csv(a / rs.CANDIDATES), rs.read_csv(b / rs.CANDIDATES)
    assert ra == rb
    ma, mb = rs.load_mesh(a), rs.load_mesh(b)
    for k in ma:
        np.testing.assert_array_equal(ma[k], mb[k])


# ---------------------------------------------------------------- one rule for paths


@pytest.mark.parametrize(
    "bad",
    ["", ".", "..", "../victim", "/tmp/victim", "a/b", "a\\b", "x\n", "a\nb", " x", "-x", "_x", ".hidden",
     f".S0.zarr.tmp-{HEX}", f".S0.old-{HEX}", "a" * 129, "ä", "a b", "a:b", None, 7, ["a"]],
)  # fmt: skip
def test_check_dataset_id_refuses(bad):
    with pytest.raises(ValueError, match="must be 1-128 characters") as err:
        check_dataset_id(bad)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("good", ["S0", "P001_supine", "a.b-c_d", "0", "a" * 128, "x..y"])
def test_check_dataset_id_accepts(good):
    assert check_dataset_id(good) == good


def test_inside(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    assert inside(out, out / "a") == (out / "a").resolve()
    for bad in (out, out / "..", out / ".." / "victim", tmp_path / "victim", Path("/etc")):
        with pytest.raises(ValueError, match="not inside"):
            inside(out, bad)
    (out / "link").symlink_to(tmp_path)
    with pytest.raises(ValueError, match="not inside"):
        inside(out, out / "link" / "victim")


def test_writer_refuses_unsafe_dataset_id(tmp_path):
    with pytest.raises(ValueError, match="dataset id"):
        sphere_store(tmp_path / "v.zarr", 9.0, dataset_id="../victim")
    with pytest.raises(ValueError, match="dataset id"):
        sphere_store(tmp_path / "..zarr", 9.0)  # the name gives id "."
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "hostile", ["../victim", "ABSOLUTE", "..", ".", "x\ny", f".S0.tmp-{HEX}", "a/../../victim"]
)
def test_dataset_id_in_store_metadata_cannot_escape_out(work, hostile, capsys):
    """The measured attack: ``ctc_cad.dataset_id`` of ``../victim`` replaced a folder beside --out,
    an absolute one made a failed dataset rmtree it. Now: that dataset fails at open, the other
    completes, nothing outside --out changes."""
    tmp, data, out, victim = work
    value = str(victim) if hostile == "ABSOLUTE" else hostile
    edit_attrs(data / "S0.zarr", lambda c: c.update(dataset_id=value))  # self-consistent: re-sealed
    before = snapshot(tmp)
    rc, err = cli(
        ["run", str(data), "--out", str(out), "--methods", METHODS, "--scheduler", "synchronous"], capsys
    )
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    st = status(summary)
    assert st["S1"] == "complete"
    bad = [k for k in st if k != "S1"]
    assert len(bad) == 1 and st[bad[0]] == "failed"
    assert summary["datasets"][bad[0]]["stage"] == "open"
    assert "dataset id" in summary["datasets"][bad[0]]["error"]
    assert check_dataset_id(bad[0]) == bad[0]  # the status key itself is safe
    assert any("failed at open" in line and "dataset id" in line for line in err)
    after = snapshot(tmp)
    assert {k: v for k, v in after.items() if not k.startswith("out")} == {
        k: v for k, v in before.items() if not k.startswith("out")
    }
    folders = sorted(p.name for p in out.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert [f for f in folders if f not in RESERVED_RESULT_NAMES] == ["S1"]


def test_store_named_dotdot_zarr_cannot_wipe_out(work, capsys):
    """A store named ``..zarr`` without a dataset id in its metadata: id ``.`` would be --out itself."""
    tmp, data, out, victim = work
    run(data, out)
    kept = snapshot(out)
    odd = data / "..zarr"
    (data / "S0.zarr").rename(odd)
    edit_attrs(odd, lambda c: c.pop("dataset_id"))
    rc, err = cli(["run", str(odd), str(data / "S1.zarr"), "--out", str(out), "--methods", METHODS,
                   "--scheduler", "synchronous"], capsys)  # fmt: skip
    assert rc == 1 and any("dataset id '.'" in line for line in err)
    after = snapshot(out)
    for name in ("S0", "S1"):  # earlier results untouched (S1 skipped, S0 not deleted)
        for key, val in kept.items():
            if key.startswith(name + "/"):
                assert after[key] == val


def test_store_names_with_newline_or_temporary_pattern(work, capsys):
    tmp, data, out, victim = work
    nl = data / "S\n0.zarr"
    shutil.move(data / "S0.zarr", nl)
    edit_attrs(nl, lambda c: c.pop("dataset_id"))
    summary = run(data, out)
    st = status(summary)
    assert st["S1"] == "complete" and sum(v == "failed" for v in st.values()) == 1
    assert all("\n" not in k for k in st)
    bad = [v for v in summary["datasets"].values() if v["status"] == "failed"][0]
    assert "dataset id" in bad["error"] and "\n" not in bad["error"] and bad["store"] == "'S\\n0.zarr'"
    # a store whose folder has our temporary-name pattern is never taken for a dataset
    tmpname = data / f".S1.zarr.tmp-{HEX}"
    shutil.copytree(data / "S1.zarr", tmpname)
    rc, err = cli(["run", str(tmpname), "--out", str(tmp / "o2"), "--methods", METHODS], capsys)
    assert rc == 1 and any("temporary" in line for line in err)


def test_user_folder_in_out_is_refused_not_deleted(work, capsys):
    tmp, data, out, victim = work
    out.mkdir()
    (out / "S0").mkdir()
    (out / "S0" / "thesis.tex").write_text("years of work\n")
    (out / "S0" / rs.COMPLETE).write_text('{"dataset_id": "S0"}')  # a look-alike, no fingerprints
    (out / "S1").symlink_to(victim, target_is_directory=True)
    user_tmp = out / f".S0.tmp-{HEX}"  # our pattern, not our marker
    user_tmp.mkdir()
    (user_tmp / "keep.txt").write_text("mine\n")
    before_out, before_victim = snapshot(out), snapshot(victim)
    rc, err = cli(
        ["run", str(data), "--out", str(out), "--methods", METHODS, "--scheduler", "synchronous"], capsys
    )
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    assert status(summary) == {"S0": "failed", "S1": "failed"}
    assert "S0, which is not a ctc-cad result folder" in summary["datasets"]["S0"]["error"]
    assert "S1 would lie outside --out" in summary["datasets"]["S1"]["error"]
    after = snapshot(out)
    for key, val in before_out.items():
        assert after[key] == val, key
    assert snapshot(victim) == before_victim


def test_only_our_temporaries_are_cleaned(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    ours = out / f".S0.tmp-{HEX}"
    ours.mkdir()
    (ours / MARKER).write_text("x")
    (ours / "partial.bin").write_bytes(b"1")
    theirs = out / f".S1.tmp-{HEX}"
    theirs.mkdir()
    (theirs / "keep").write_text("x")
    linked = out / f".S2.tmp-{HEX}"
    linked.symlink_to(theirs, target_is_directory=True)
    tmpfile = out / f".summary.json.tmp-{HEX}"
    tmpfile.write_text("{}")
    removed = rs.clean_temporaries(out)
    assert sorted(removed) == sorted([ours, tmpfile])
    assert theirs.exists() and (theirs / "keep").exists() and linked.is_symlink()


def test_is_volume_store(work, tmp_path):
    from ctc_cad.storage.volume import is_volume_store

    _, data, _, victim = work
    assert is_volume_store(data / "S0.zarr")
    assert not is_volume_store(victim) and not is_volume_store(victim / "notes.txt")
    (victim / "zarr.json").write_text('{"attributes": {}}')
    assert not is_volume_store(victim)
    (tmp_path / "link.zarr").symlink_to(data / "S0.zarr")
    assert not is_volume_store(tmp_path / "link.zarr")


def test_replacing_only_what_we_made(tmp_path):
    target = tmp_path / "S0"
    target.mkdir()
    (target / "x").write_text("user")
    with pytest.raises(FileExistsError, match="not made by ctc-cad"):
        with atomic_directory(target, overwrite=True, may_replace=lambda p: rs.is_result_dir(p, "S0")) as t:
            (t / "y").write_text("new")
    assert os.listdir(target) == ["x"] and os.listdir(tmp_path) == ["S0"]


@pytest.mark.parametrize("where", ["same", "inside", "folder"])
def test_out_inside_an_input_is_refused(work, where, capsys):
    tmp, data, out, victim = work
    store = data / "S0.zarr"
    before = snapshot(data)
    if where == "same":
        args = ["run", str(store), "--out", str(store)]
    elif where == "inside":
        args = ["run", str(store), "--out", str(store / "results")]
    else:
        args = ["run", str(data), "--out", str(data)]
    rc, err = cli(args + ["--methods", METHODS], capsys)
    assert rc == 2 and len(err) == 1 and "choose a separate folder" in err[0]
    assert snapshot(data) == before


@pytest.mark.parametrize("name", ["summary.json", "report.html", "datasets"])
def test_user_item_in_place_of_a_cohort_file_is_refused(work, name, capsys):
    tmp, data, out, victim = work
    out.mkdir()
    path = out / name
    if name == "datasets":
        path.write_text("a file where the report's page folder goes\n")
    else:
        path.mkdir()
        (path / "mine.txt").write_text("keep\n")
    before = snapshot(out)
    rc, err = cli(["run", str(data), "--out", str(out), "--methods", METHODS], capsys)
    assert rc == 2 and len(err) == 1 and f"named {name!r} that ctc-cad would replace" in err[0]
    assert snapshot(out) == before


def test_failure_keyed_by_folder_name_does_not_hide_the_dataset_with_that_id(work):
    tmp, data, out, victim = work
    # "A.zarr" claims id S0 first; the folder "S0.zarr" fails (bad id) and "S1.zarr" duplicates it
    copy_store(data / "S0.zarr", data / "A.zarr")
    edit_attrs(data / "S0.zarr", lambda c: c.update(dataset_id="../x"))
    edit_attrs(data / "S1.zarr", lambda c: c.update(dataset_id="S0"))
    summary = run(data, out)
    entries = summary["datasets"]
    assert entries["S0"]["status"] == "complete" and entries["S0"]["store"] == "A.zarr"
    failed = sorted((v["store"], v["error"]) for v in entries.values() if v["status"] == "failed")
    assert [f[0] for f in failed] == ["S0.zarr", "S1.zarr"]
    assert "appears twice (also A.zarr)" in failed[1][1] and "dataset id '../x'" in failed[0][1]
    # the other order: the failure keyed "S0" comes first, then "T.zarr" claims id S0
    shutil.move(data / "A.zarr", data / "T.zarr")
    shutil.rmtree(data / "S1.zarr")
    entries = run(data, tmp / "o2")["datasets"]
    assert entries["S0"]["status"] == "complete" and entries["S0"]["store"] == "T.zarr"
    assert [v["store"] for v in entries.values() if v["status"] == "failed"] == ["S0.zarr"]


def test_reserved_names_are_refused(work):
    tmp, data, out, victim = work
    edit_attrs(data / "S0.zarr", lambda c: c.update(dataset_id="summary.json"))
    summary = run(data, out)
    st = status(summary)
    assert st["S1"] == "complete" and (out / "summary.json").is_file()
    assert any(
        v["status"] == "failed" and "name the run writes" in v["error"] for v in summary["datasets"].values()
    )


# ---------------------------------------------------------------- integrity


def test_overwritten_bytes_in_a_chunk_fail_that_dataset_naming_the_chunk(work, capsys):
    tmp, data, out, victim = work
    chunk = chunk_files(data / "S0.zarr")[1]
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2 : len(raw) // 2 + 32] = bytes(
        (b ^ 0x5A) for b in raw[len(raw) // 2 : len(raw) // 2 + 32]
    )
    chunk.write_bytes(bytes(raw))
    key = chunk.relative_to(data / "S0.zarr").as_posix()
    rc, err = cli(
        ["run", str(data), "--out", str(out), "--methods", METHODS, "--scheduler", "synchronous"], capsys
    )
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    assert status(summary) == {"S0": "failed", "S1": "complete"}
    assert f"chunk {key} is damaged" in summary["datasets"]["S0"]["error"]
    assert [line for line in err if "dataset S0" in line] == [
        f"ctc-cad: dataset S0 failed at open: ValueError: S0.zarr: chunk {key} is damaged (checksum mismatch)"
    ]
    # damage appearing after the check (a read inside a task): zarr's crc32c codec refuses it and
    # read_region names the chunk
    with pytest.raises(ValueError, match=f"chunk {key} is damaged"):
        read_region(data / "S0.zarr")


def test_deleted_chunk_fails_that_dataset(work):
    tmp, data, out, victim = work
    chunk = chunk_files(data / "S0.zarr")[1]
    key = chunk.relative_to(data / "S0.zarr").as_posix()
    chunk.unlink()
    summary = run(data, out)
    assert status(summary) == {"S0": "failed", "S1": "complete"}
    assert f"chunk {key} is missing" in summary["datasets"]["S0"]["error"]
    with pytest.raises(ValueError, match=f"chunk {key} is missing"):
        read_region(data / "S0.zarr", (0, 0, 0), (40, 36, 36))
    # a box that needs only the other chunks still reads
    assert read_region(data / "S0.zarr", (0, 0, 0), (8, 36, 36)).shape == (8, 36, 36)


def test_a_store_opened_once_still_checks_each_box_it_reads(work):
    """RegionReader (a task reading several boxes) checks the metadata once, but every read
    still finds a chunk deleted or damaged after the store was opened."""
    tmp, data, out, victim = work
    reader = RegionReader(data / "S0.zarr")
    assert reader.attrs == read_attrs(data / "S0.zarr")
    whole = read_region(data / "S0.zarr")
    assert np.array_equal(reader.read(), whole)
    assert np.array_equal(reader.read((3, 5, 7), (20, 30, 31)), whole[3:20, 5:30, 7:31])
    chunks = chunk_files(data / "S0.zarr")
    gone, bad = chunks[1], chunks[2]
    gone_key = gone.relative_to(data / "S0.zarr").as_posix()
    bad_key = bad.relative_to(data / "S0.zarr").as_posix()
    gone.unlink()
    raw = bytearray(bad.read_bytes())
    raw[len(raw) // 2] ^= 0x5A
    bad.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=f"chunk {gone_key} is missing"):
        reader.read()
    idx = [int(v) for v in bad_key.split("/")[2:]]
    lo = [i * c for i, c in zip(idx, open_volume(data / "S0.zarr").data.chunksize, strict=True)]
    with pytest.raises(ValueError, match=f"chunk {bad_key} is damaged"):
        reader.read(lo, [v + 1 for v in lo])
    assert np.array_equal(reader.read((0, 0, 0), (8, 36, 36)), whole[:8, :36, :36])  # needs chunk 0 only


def test_extra_chunk_or_swapped_chunks_are_caught(work):
    tmp, data, out, victim = work
    a, b, c = chunk_files(data / "S0.zarr")
    ta, tb = a.read_bytes(), b.read_bytes()
    a.write_bytes(tb)
    b.write_bytes(ta)  # both carry valid CRC-32C; only the manifest knows where each belongs
    with pytest.raises(ValueError, match="is damaged"):
        verify_store(data / "S0.zarr")
    shutil.copy(
        data / "S1.zarr" / "0" / "c" / "0" / "0" / "0", data / "S1.zarr" / "0" / "c" / "0" / "0" / "1"
    )
    with pytest.raises(ValueError, match="unexpected file 0/c/0/0/1"):
        verify_store(data / "S1.zarr")


@pytest.mark.parametrize(
    "edit",
    [
        lambda c: c.update(spacing=[1.0, 0.9, 0.95]),
        lambda c: c.update(ground_truth={"polyps": [{"id": 1, "centre_mm": [1, 1, 1], "size_mm": 6}]}),
        lambda c: c.pop("ground_truth"),
    ],
)
def test_changed_metadata_is_caught(work, edit):
    tmp, data, out, victim = work
    edit_attrs(data / "S0.zarr", edit, reseal=False)
    with pytest.raises(ValueError, match="metadata changed since the store was written"):
        open_volume(data / "S0.zarr")
    meta = json.loads((data / "S1.zarr" / "0" / "zarr.json").read_text())
    meta["fill_value"] = 40
    (data / "S1.zarr" / "0" / "zarr.json").write_text(json.dumps(meta))
    summary = run(data, out)
    assert status(summary) == {"S0": "failed", "S1": "failed"}
    assert all("metadata changed" in v["error"] for v in summary["datasets"].values())


def test_store_without_checksums_still_opens_and_runs(work, pristine):
    """A store written before integrity records: no crc32c codec, no manifest."""
    import zarr

    tmp, data, out, victim = work
    _, stores, ref = pristine
    old = data / "S0.zarr"
    hu = open_volume(old).values
    shutil.rmtree(old)
    sphere_store(old, 9.0)
    g = zarr.open_group(str(old), mode="r+")
    from zarr.codecs import BloscCodec

    del g["0"]
    arr = g.create_array("0", shape=hu.shape, dtype="int16", chunks=(16, 36, 36), fill_value=-1024,
                         compressors=BloscCodec(cname="zstd", clevel=1, shuffle="shuffle"),
                         dimension_names=("z", "y", "x"))  # fmt: skip
    arr[:] = hu
    strip_integrity(old)
    assert "crc32c" not in (old / "0" / "zarr.json").read_text()
    assert verify_store(old) == {"verified": False, "chunks": 0}
    summary = run(data, out)
    assert status(summary) == {"S0": "complete", "S1": "complete"}
    same_results(out / "S0", ref / "S0")


@pytest.mark.parametrize("damage", ["delete", "alter"])
def test_damaged_result_is_recomputed_on_rerun(work, pristine, damage):
    tmp, data, out, victim = work
    _, _, ref = pristine
    run(data, out)
    target = out / "S0" / (rs.CANDIDATES if damage == "delete" else rs.MESH)
    if damage == "delete":
        target.unlink()
    else:
        raw = bytearray(target.read_bytes())
        raw[-40] ^= 0xFF
        target.write_bytes(bytes(raw))
    summary = run(data, out)
    assert status(summary) == {"S0": "complete", "S1": "skipped"}
    same_results(out / "S0", ref / "S0")
    # the third run finds everything current
    assert status(run(data, out)) == {"S0": "skipped", "S1": "skipped"}


# ---------------------------------------------------------------- resource bounds


def test_huge_declared_shape_is_refused_before_allocation(work):
    """100000^3 voxels declared in the array metadata (a store without integrity record, so
    only the size cap stands between it and a 2 PB allocation)."""
    tmp, data, out, victim = work
    store = data / "S0.zarr"
    meta = json.loads((store / "0" / "zarr.json").read_text())
    meta["shape"] = [100000, 100000, 100000]
    (store / "0" / "zarr.json").write_text(json.dumps(meta))
    strip_integrity(store)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    summary = run(data, out)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert status(summary) == {"S0": "failed", "S1": "complete"}
    assert "more than the cap" in summary["datasets"]["S0"]["error"]
    assert (rss1 - rss0) * 1024 < 500e6  # ru_maxrss is in KiB on Linux
    # the cap is configurable: a tight one refuses the small store too
    summary = run(data / "S1.zarr", tmp / "o2", max_voxels=1000)
    assert "more than the cap of 1e+03" in summary["datasets"]["S1"]["error"]


def test_huge_extent_is_refused_before_the_graph(work):
    tmp, data, out, victim = work
    edit_attrs(data / "S0.zarr", lambda c: c.update(spacing=[1e5, 1e5, 1e5]))
    summary = run(data, out)
    assert status(summary) == {"S0": "failed", "S1": "complete"}
    assert (
        summary["datasets"]["S0"]["stage"] == "graph" and "mesh chunks" in summary["datasets"]["S0"]["error"]
    )


def test_memory_budget_refuses_a_dataset_that_cannot_fit(work):
    tmp, data, out, victim = work
    need = 40 * 36 * 36 * cohort.MESH_BYTES_PER_VOXEL
    summary = run(data, out, memory_limit=int(need * 0.5))
    assert status(summary) == {"S0": "failed", "S1": "failed"}
    assert all("a task may use" in v["error"] for v in summary["datasets"].values())
    assert status(run(data, tmp / "o2", memory_limit="1GiB")) == {"S0": "complete", "S1": "complete"}
    # the threads scheduler shares one process's limit among its threads
    summary = run(data, tmp / "o3", memory_limit=int(need * 1.5), scheduler="threads", workers=2)
    assert status(summary) == {"S0": "failed", "S1": "failed"}


def test_graph_construction_error_is_that_datasets_failure(work, monkeypatch):
    tmp, data, out, victim = work
    real = cohort.ds_graph.dataset_graph

    def flaky(store, *a, **kw):
        if Path(store).name == "S0.zarr":
            raise MemoryError("simulated")
        return real(store, *a, **kw)

    monkeypatch.setattr(cohort.ds_graph, "dataset_graph", flaky)
    summary = run(data, out)
    assert status(summary) == {"S0": "failed", "S1": "complete"}
    assert summary["datasets"]["S0"]["error"] == "MemoryError: simulated"


def test_store_deleted_after_its_dataset_completed(work, monkeypatch):
    tmp, data, out, victim = work
    real = cohort.compute_all

    def then_delete(graphs, **kw):
        res = real(graphs, **kw)
        shutil.rmtree(data / "S0.zarr")
        return res

    monkeypatch.setattr(cohort, "compute_all", then_delete)
    summary = run(data, out)
    assert status(summary) == {"S0": "complete", "S1": "complete"}
    assert json.loads((out / "summary.json").read_text())["n_failed"] == 0


# ---------------------------------------------------------------- no hangs


@pytest.mark.parametrize("kind", ["silent", "closed", "unreachable"])
def test_unanswering_scheduler_ends_in_seconds_with_one_line(work, kind, silent_port, capsys):
    tmp, data, out, victim = work
    address = {
        "silent": f"tcp://127.0.0.1:{silent_port}",
        "closed": f"tcp://127.0.0.1:{closed_port()}",
        "unreachable": "tcp://192.0.2.1:8786",  # TEST-NET-1: never routed
    }[kind]
    t0 = time.monotonic()
    rc, err = cli(["run", str(data), "--out", str(out), "--methods", METHODS,
                   "--scheduler", address, "--connect-timeout", "2"], capsys)  # fmt: skip
    took = time.monotonic() - t0
    assert rc == 2 and took < 10
    assert len(err) == 1 and err[0].startswith("ctc-cad: error: ") and "scheduler" in err[0]
    assert not (out / "S0").exists()


def test_probe_default_timeout_from_dask_config(silent_port):
    import dask

    t0 = time.monotonic()
    with dask.config.set({"ctc_cad.connect-timeout": 1.0}):
        with pytest.raises(SchedulerError, match="no answer"):
            probe_scheduler(
                f"tcp://127.0.0.1:{silent_port}", timeout=dask.config.get("ctc_cad.connect-timeout")
            )
    assert time.monotonic() - t0 < 4


def test_scheduler_without_workers_is_reported(work, capsys):
    from distributed import LocalCluster

    tmp, data, out, victim = work
    with LocalCluster(
        n_workers=0, processes=False, protocol="tcp://", host="127.0.0.1", dashboard_address=":0"
    ) as cluster:
        t0 = time.monotonic()
        rc, err = cli(["run", str(data), "--out", str(out), "--methods", METHODS, "--scheduler",
                       cluster.scheduler_address, "--worker-timeout", "1"], capsys)  # fmt: skip
        assert rc == 2 and time.monotonic() - t0 < 10
        assert len([e for e in err if e.startswith("ctc-cad: error:")]) == 1
        assert "has no workers" in err[-1]


_RELEASE = threading.Event()  # module level: the graph is pickled even for an in-process cluster
_REAL_MESH = cohort.ds_graph.mesh_surface  # a cluster run's mesh stage is this one task (cohort.slab_tasks)


def _slow_mesh(store):
    _RELEASE.wait(30)
    return _REAL_MESH(store)


@pytest.mark.parametrize("event", ["scheduler", "workers"])
def test_cluster_lost_during_the_run_ends_it(work, monkeypatch, event, capsys):
    """The scheduler stops, or its last worker leaves, while tasks run: one line, exit 2, in seconds."""
    from distributed import LocalCluster

    tmp, data, out, victim = work
    _RELEASE.clear()
    monkeypatch.setattr(cohort.ds_graph, "mesh_surface", _slow_mesh)
    cluster = LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp://",
                           host="127.0.0.1", dashboard_address=":0")  # fmt: skip
    try:
        if event == "scheduler":
            threading.Timer(2.0, cluster.close).start()
        else:
            threading.Timer(2.0, lambda: cluster.scale(0)).start()
        t0 = time.monotonic()
        rc, err = cli(["run", str(data), "--out", str(out), "--methods", METHODS, "--scheduler",
                       cluster.scheduler_address, "--connect-timeout", "2", "--worker-timeout", "2"], capsys)  # fmt: skip
        assert rc == 2 and time.monotonic() - t0 < 20
        errors = [e for e in err if e.startswith("ctc-cad: error:")]
        assert len(errors) == 1 and ("scheduler" in errors[0] or "no workers" in errors[0])
    finally:
        _RELEASE.set()
        with contextlib.suppress(Exception):  # closed already by the timer
            cluster.close()


def test_real_scheduler_passes_the_probe_and_runs(work, pristine):
    from distributed import LocalCluster

    tmp, data, out, victim = work
    _, _, ref = pristine
    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        protocol="tcp://",
        host="127.0.0.1",
        dashboard_address=":0",
    ) as cluster:
        probe_scheduler(cluster.scheduler_address, timeout=5)
        summary = run(data, out, scheduler=cluster.scheduler_address)
    assert status(summary) == {"S0": "complete", "S1": "complete"}
    same_results(out / "S0", ref / "S0")
    assert summary["scheduler"] == "tcp://"  # no host names in the outputs


# ---------------------------------------------------------------- privacy and concurrency


def test_outputs_record_no_absolute_paths(work):
    tmp, data, out, victim = work
    chunk_files(data / "S1.zarr")[0].unlink()  # a failure message too
    summary = run([data / "S0.zarr", (data / "S1.zarr").resolve()], out.resolve())
    assert status(summary) == {"S0": "complete", "S1": "failed"}
    rec = json.loads((out / "S0" / rs.COMPLETE).read_text())
    assert rec["store"] == "S0.zarr"
    for text in ((out / "summary.json").read_text(), (out / "S0" / rs.COMPLETE).read_text()):
        assert str(tmp) not in text and str(tmp.resolve()) not in text
    assert summary["datasets"]["S1"]["store"] == "S1.zarr"
    assert summary["datasets"]["S1"]["error"].startswith("ValueError: S1.zarr: chunk 0/c/0/0/0 is missing")


def test_second_run_into_the_same_out_refuses(work, capsys):
    tmp, data, out, victim = work
    out.mkdir()
    with rs.results_lock(out):
        before = snapshot(out)
        rc, err = cli(["run", str(data), "--out", str(out), "--methods", METHODS], capsys)
        assert rc == 2 and len(err) == 1 and "another ctc-cad run" in err[0] and str(os.getpid()) in err[0]
        assert snapshot(out) == before
    assert status(run(data, out)) == {"S0": "complete", "S1": "complete"}


def test_lock_of_a_killed_run_is_released(work):
    tmp, data, out, victim = work
    out.mkdir()
    code = (
        "import sys, time; from ctc_cad.storage.results import results_lock\n"
        "with results_lock(sys.argv[1]):\n    print('locked', flush=True); time.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(rs.ResultsBusyError, match=f"pid {proc.pid}"):
            run(data, out)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert status(run(data, out)) == {"S0": "complete", "S1": "complete"}


def _fingerprint_by_hand(root: Path) -> str:
    # the fingerprint's definition, written out: every file's relative path and a NUL, then
    # "h" and the BLAKE2b-64 of a chunk the integrity manifest lists, or "b" and the bytes
    import hashlib

    integ = json.loads((root / "zarr.json").read_text())["attributes"]["ctc_cad"]["integrity"]
    listed = {f"{name}/{key}" for name, keys in integ["chunks"].items() for key in keys}
    h = hashlib.blake2b(digest_size=16)
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        rel = p.relative_to(root).as_posix()
        if rel in listed:
            h.update(
                rel.encode() + b"\0h" + hashlib.blake2b(p.read_bytes(), digest_size=8).hexdigest().encode()
            )
        else:
            h.update(rel.encode() + b"\0b" + p.read_bytes())
    return h.hexdigest()


@pytest.fixture
def opened(monkeypatch) -> list[Path]:
    """The files opened for reading bytes from now on (Path.open in a binary mode), in order."""
    seen: list[Path] = []
    real_open = Path.open

    def counting_open(self, mode="r", *args, **kwargs):
        if "b" in mode:
            seen.append(Path(self))
        return real_open(self, mode, *args, **kwargs)

    monkeypatch.setattr(Path, "open", counting_open)
    return seen


def test_check_and_fingerprint_read_each_chunk_once(tmp_path, opened):
    """The cohort's planning checks a store and takes its fingerprint in one read of its files;
    the fingerprint is the same as alone and as its definition, changes with any byte of the
    metadata or of a chunk, and a damaged chunk still fails the check by name."""
    store = sphere_store(tmp_path / "S0.zarr", 9.0)
    chunks = chunk_files(store)
    assert len(chunks) >= 3
    opened.clear()  # (what making the store opened)
    report = verify_store(store, fingerprint=True)
    assert report["verified"] and report["chunks"] >= len(chunks)
    for c in chunks:
        assert opened.count(c) == 1, c
    assert report["fingerprint"] == _fingerprint_by_hand(store) == rs.store_fingerprint(store)
    assert "fingerprint" not in verify_store(store)
    # any byte of a chunk or of the metadata changes it
    before = report["fingerprint"]
    meta = store / "0" / "zarr.json"
    text = meta.read_text()
    meta.write_text(text + " ")
    assert rs.store_fingerprint(store) != before
    meta.write_text(text)
    assert rs.store_fingerprint(store) == before

    key = chunks[0].relative_to(store / "0").as_posix()
    good = chunks[0].read_bytes()
    chunks[0].write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    assert rs.store_fingerprint(store) != before  # a chunk's byte changes it too
    with pytest.raises(ValueError, match=f"chunk 0/{key} is damaged"):
        verify_store(store, fingerprint=True)
    chunks[0].write_bytes(good)
    assert verify_store(store, fingerprint=True)["fingerprint"] == before


@pytest.mark.parametrize("where", ["chunk", "array folder", "other file"])
def test_a_link_anywhere_in_a_store_is_refused_unread(tmp_path, opened, where):
    """A store written by ctc-cad holds no links: a linked chunk, array folder or any other
    file (which could point at another store, a device or /proc) fails the check by name, and
    no file is read before it does."""
    store = sphere_store(tmp_path / "S0.zarr", 9.0)
    elsewhere = tmp_path / "elsewhere"
    if where == "chunk":
        link = chunk_files(store)[1]
        elsewhere.write_bytes(link.read_bytes())
        link.unlink()
        link.symlink_to(elsewhere)
    elif where == "array folder":
        link = store / "0"
        shutil.move(link, elsewhere)
        link.symlink_to(elsewhere, target_is_directory=True)
    else:
        link = store / "notes"
        elsewhere.write_bytes(b"x" * 64)
        link.symlink_to(elsewhere)
    rel = link.relative_to(store).as_posix()
    opened.clear()  # (what making the store and the link opened)
    for fingerprint in (False, True):
        with pytest.raises(ValueError, match=f": {rel} is a symbolic link"):
            verify_store(store, fingerprint=fingerprint)
    assert opened == []
