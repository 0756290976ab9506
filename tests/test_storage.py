"""Volume stores: zarr v3 layout, OME-Zarr 0.5 metadata, atomic commits, lazy opening."""

import copy
import json
import os
import pickle
import re
import shutil

import dask.array as da
import numpy as np
import pytest
import xarray as xr

from ctc_cad.storage.atomic import atomic_directory, is_temporary_name
from ctc_cad.storage.volume import (
    VolumeWriter,
    default_chunks,
    ome_metadata,
    open_labels,
    open_volume,
    read_attrs,
    to_int16_hu,
    validate_ome,
    write_volume,
)

SPACING = (1.25, 0.7, 0.8)
ORIGIN = (-100.0, 12.5, -33.0)


@pytest.fixture
def volume():
    rng = np.random.default_rng(1)
    hu = rng.integers(-1024, 3000, size=(37, 18, 23)).astype(np.int16)
    labels = rng.integers(0, 11, size=hu.shape).astype(np.uint8)
    return hu, labels


def _leftovers(folder):
    return sorted(p for p in os.listdir(folder) if p.startswith("."))


# ---------------------------------------------------------------- chunks


def test_default_chunks_rule():
    assert default_chunks((400, 512, 512)) == (32, 256, 256)
    nbytes = np.prod(default_chunks((400, 512, 512))) * 2
    assert 1e6 <= nbytes <= 8e6
    # small slices: capped at 64 slices, clipped to the shape
    assert default_chunks((500, 100, 120)) == (64, 100, 120)
    assert default_chunks((10, 20, 30)) == (10, 20, 30)
    # 384 x 384 in-plane: 256-pixel tiles, 32 slices (4 MiB of int16)
    assert default_chunks((300, 384, 384)) == (32, 256, 256)


# ---------------------------------------------------------------- round trip


def test_write_open_round_trip(tmp_path, volume):
    hu, labels = volume
    gt = {"polyps": [{"id": 1, "centre_mm": [1.0, 2.0, 3.0], "size_mm": 7.5, "shape": "sessile"}]}
    attrs = {
        "dataset_id": "p001-supine",
        "patient_id": "p001",
        "position": "supine",
        "source_format": "synthetic",
        "ground_truth": gt,
        "seed": 7,
    }
    out = write_volume(
        tmp_path / "v.zarr",
        hu,
        spacing=SPACING,
        origin=ORIGIN,
        attrs=attrs,
        labels=labels,
        chunks=(8, 10, 23),
    )
    assert out == tmp_path / "v.zarr"
    assert _leftovers(tmp_path) == []

    v = open_volume(out)
    assert isinstance(v, xr.DataArray)
    assert isinstance(v.data, da.Array)
    assert v.dims == ("z", "y", "x")
    assert v.dtype == np.int16
    assert v.data.chunks[0][:2] == (8, 8) and v.data.chunks[1] == (10, 8)
    np.testing.assert_array_equal(v.values, hu)
    for i, ax in enumerate("zyx"):
        np.testing.assert_allclose(v[ax].values, ORIGIN[i] + np.arange(hu.shape[i]) * SPACING[i])
    # a voxel's coordinate is origin + index * spacing
    assert v.z[5].item() == pytest.approx(-100.0 + 5 * 1.25)
    assert v.attrs["spacing"] == SPACING
    assert v.attrs["origin"] == ORIGIN
    assert v.attrs["dataset_id"] == "p001-supine"
    assert v.attrs["patient_id"] == "p001"
    assert v.attrs["position"] == "supine"
    assert v.attrs["source_format"] == "synthetic"
    assert v.attrs["ground_truth"] == gt
    assert v.attrs["seed"] == 7
    assert isinstance(v.attrs["ingest_version"], str)

    lab = open_labels(out)
    assert lab.dtype == np.uint8 and isinstance(lab.data, da.Array)
    np.testing.assert_array_equal(lab.values, labels)
    np.testing.assert_allclose(lab.x.values, v.x.values)

    ra = read_attrs(out)
    assert ra["shape"] == list(hu.shape)
    assert ra["spacing"] == list(SPACING) and ra["origin"] == list(ORIGIN)
    assert ra["ground_truth"] == gt
    json.dumps(ra)  # plain JSON


def test_defaults_and_no_labels(tmp_path, volume):
    hu, _ = volume
    p = write_volume(tmp_path / "case_7.zarr", hu.astype(np.float32) + 0.4, spacing=SPACING)
    v = open_volume(p)
    np.testing.assert_array_equal(v.values, hu)  # floats rounded to nearest HU
    assert v.attrs["origin"] == (0.0, 0.0, 0.0)
    assert v.attrs["dataset_id"] == "case_7"
    assert v.attrs["position"] == "unknown"
    assert v.attrs["ground_truth"] is None
    assert open_labels(p) is None


def test_dask_graph_pickles(tmp_path, volume):
    # process/distributed schedulers ship the graph to other processes
    hu, _ = volume
    p = write_volume(tmp_path / "v.zarr", hu, spacing=SPACING, chunks=(5, 18, 23))
    arr = pickle.loads(pickle.dumps(open_volume(p).data))
    assert int(arr.sum().compute(scheduler="synchronous")) == int(hu.astype(np.int64).sum())


def test_open_volume_rechunk(tmp_path, volume):
    hu, _ = volume
    p = write_volume(tmp_path / "v.zarr", hu, spacing=SPACING)
    v = open_volume(p, chunks=(10, 18, 23))
    assert v.data.chunks[0] == (10, 10, 10, 7)
    np.testing.assert_array_equal(v.values, hu)


# ---------------------------------------------------------------- on-disk layout


def test_zarr_json_layout(tmp_path, volume):
    hu, labels = volume
    p = write_volume(
        tmp_path / "v.zarr", hu, spacing=SPACING, origin=ORIGIN, attrs={"dataset_id": "d1"}, labels=labels
    )
    group = json.loads((p / "zarr.json").read_text())
    assert group["zarr_format"] == 3 and group["node_type"] == "group"
    ome = group["attributes"]["ome"]
    assert ome == {
        "version": "0.5",
        "multiscales": [
            {
                "name": "d1",
                "axes": [
                    {"name": "z", "type": "space", "unit": "millimeter"},
                    {"name": "y", "type": "space", "unit": "millimeter"},
                    {"name": "x", "type": "space", "unit": "millimeter"},
                ],
                "datasets": [
                    {
                        "path": "0",
                        "coordinateTransformations": [
                            {"type": "scale", "scale": list(SPACING)},
                            {"type": "translation", "translation": list(ORIGIN)},
                        ],
                    }
                ],
            }
        ],
    }
    ctc = group["attributes"]["ctc_cad"]
    assert ctc["complete"] is True
    for key in (
        "dataset_id",
        "patient_id",
        "position",
        "source_format",
        "ingest_version",
        "spacing",
        "origin",
        "ground_truth",
    ):
        assert key in ctc
    arr = json.loads((p / "0" / "zarr.json").read_text())
    assert arr["node_type"] == "array" and arr["data_type"] == "int16"
    assert arr["shape"] == list(hu.shape)
    assert arr["dimension_names"] == ["z", "y", "x"]
    assert arr["fill_value"] == -1024
    codecs = json.dumps(arr["codecs"])
    assert "blosc" in codecs and "zstd" in codecs
    lab = json.loads((p / "labels" / "structures" / "0" / "zarr.json").read_text())
    assert lab["data_type"] == "uint8" and lab["chunk_grid"] == arr["chunk_grid"]


def test_compression_is_effective(tmp_path):
    hu = np.full((64, 128, 128), 40, dtype=np.int16)
    hu[:, 30:90, 30:90] = -1000
    p = write_volume(tmp_path / "v.zarr", hu, spacing=SPACING)
    stored = sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    assert stored < hu.nbytes / 20


# ---------------------------------------------------------------- validate_ome


def _good_attrs():
    return {"ome": ome_metadata("x", SPACING, ORIGIN)}


def test_validate_ome_accepts_ours_and_variants():
    validate_ome(_good_attrs(), ndim=3)
    a = _good_attrs()
    del a["ome"]["multiscales"][0]["datasets"][0]["coordinateTransformations"][1]  # scale only
    validate_ome(a)
    a = _good_attrs()
    m = a["ome"]["multiscales"][0]
    m["axes"].insert(0, {"name": "c", "type": "channel"})
    m["axes"].insert(0, {"name": "t", "type": "time", "unit": "second"})
    m["datasets"][0]["coordinateTransformations"] = [{"type": "scale", "scale": [1, 1, 1, 1, 1]}]
    m["datasets"].append(
        {
            "path": "1",
            "coordinateTransformations": [
                {"type": "scale", "scale": [1, 1, 2, 2, 2]},
                {"type": "translation", "translation": [0, 0, 0.5, 0.5, 0.5]},
            ],
        }
    )
    validate_ome(a, ndim=5)


def _mutate(fn):
    a = _good_attrs()
    fn(a)
    return a


def _ms(a):
    return a["ome"]["multiscales"][0]


def _cts(a):
    return _ms(a)["datasets"][0]["coordinateTransformations"]


BROKEN = {
    "no ome": ("no 'ome'", lambda a: a.pop("ome")),
    "version 0.4": ("version", lambda a: a["ome"].update(version="0.4")),
    "no multiscales": ("multiscales", lambda a: a["ome"].pop("multiscales")),
    "empty multiscales": ("multiscales", lambda a: a["ome"].update(multiscales=[])),
    "one axis": ("2 to 5 axes", lambda a: _ms(a).update(axes=_ms(a)["axes"][:1])),
    "bad axis type": ("type 'depth'", lambda a: _ms(a)["axes"][0].update(type="depth")),
    "unit mm": ("unit 'mm'", lambda a: _ms(a)["axes"][1].update(unit="mm")),
    "time unit on space": ("space unit 'second'", lambda a: _ms(a)["axes"][1].update(unit="second")),
    "duplicate names": ("unique", lambda a: _ms(a)["axes"][1].update(name="z")),
    "channel after space": ("ordered", lambda a: _ms(a)["axes"].append({"name": "c", "type": "channel"})),
    "no datasets": ("'datasets'", lambda a: _ms(a).update(datasets=[])),
    "dataset without path": ("'path'", lambda a: _ms(a)["datasets"][0].pop("path")),
    "no transforms": (
        "coordinateTransformations",
        lambda a: _ms(a)["datasets"][0].pop("coordinateTransformations"),
    ),
    "translation first": ("must be 'scale'", lambda a: _cts(a).reverse()),
    "two scales": ("must be 'translation'", lambda a: _cts(a).__setitem__(1, copy.deepcopy(_cts(a)[0]))),
    "scale too short": ("scale must be a list of 3", lambda a: _cts(a)[0].update(scale=[1.0, 1.0])),
    "translation too long": (
        "translation must be a list of 3",
        lambda a: _cts(a)[1].update(translation=[0.0] * 4),
    ),
    "negative scale": ("> 0", lambda a: _cts(a)[0].update(scale=[1.0, -0.7, 0.8])),
    "nan scale": ("finite", lambda a: _cts(a)[0].update(scale=[1.0, float("nan"), 0.8])),
    "string scale": ("finite", lambda a: _cts(a)[0].update(scale=["1", 1.0, 1.0])),
    "extra transform": (
        "at most",
        lambda a: _cts(a).append({"type": "translation", "translation": [0, 0, 0]}),
    ),
    "duplicate paths": (
        "paths must be unique",
        lambda a: _ms(a)["datasets"].append(copy.deepcopy(_ms(a)["datasets"][0])),
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_validate_ome_rejects(case):
    match, fn = BROKEN[case]
    with pytest.raises(ValueError, match=re.escape(match)) as err:
        validate_ome(_mutate(fn))
    assert "\n" not in str(err.value)


def test_validate_ome_ndim_mismatch():
    with pytest.raises(ValueError, match="3 axes but the array has 4"):
        validate_ome(_good_attrs(), ndim=4)


# ---------------------------------------------------------------- VolumeWriter


def test_volume_writer_unaligned_slabs(tmp_path, volume):
    hu, labels = volume
    with VolumeWriter(
        tmp_path / "w.zarr", hu.shape, spacing=SPACING, origin=ORIGIN, with_labels=True, chunks=(8, 18, 23)
    ) as w:
        assert w.chunks == (8, 18, 23)
        # out of order and not chunk-aligned
        for z0, z1 in [(30, 37), (0, 5), (5, 19), (19, 30)]:
            w.write(z0, hu[z0:z1], labels[z0:z1])
        assert not (tmp_path / "w.zarr").exists()  # only the temporary exists until commit
        assert len(_leftovers(tmp_path)) == 1 and is_temporary_name(_leftovers(tmp_path)[0])
    np.testing.assert_array_equal(open_volume(tmp_path / "w.zarr").values, hu)
    np.testing.assert_array_equal(open_labels(tmp_path / "w.zarr").values, labels)
    assert _leftovers(tmp_path) == []


def test_volume_writer_exception_leaves_nothing(tmp_path, volume):
    hu, _ = volume
    with pytest.raises(RuntimeError, match="boom"):
        with VolumeWriter(tmp_path / "w.zarr", hu.shape, spacing=SPACING, origin=ORIGIN) as w:
            w.write(0, hu[:10])
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []


def test_volume_writer_missing_slices_is_error(tmp_path, volume):
    hu, _ = volume
    with pytest.raises(ValueError, match="3 of 37 slices never written"):
        with VolumeWriter(tmp_path / "w.zarr", hu.shape, spacing=SPACING, origin=ORIGIN) as w:
            w.write(0, hu[:20])
            w.write(23, hu[23:])
    assert os.listdir(tmp_path) == []


def test_volume_writer_bad_slabs(tmp_path, volume):
    hu, labels = volume
    with pytest.raises(ValueError, match="shape"):
        with VolumeWriter(tmp_path / "w.zarr", hu.shape, spacing=SPACING, origin=ORIGIN) as w:
            w.write(0, hu[:4, :, :-1])
    with pytest.raises(ValueError, match="outside"):
        with VolumeWriter(tmp_path / "w.zarr", hu.shape, spacing=SPACING, origin=ORIGIN) as w:
            w.write(35, hu[:4])
    with pytest.raises(ValueError, match="labels_slab is required"):
        with VolumeWriter(tmp_path / "w.zarr", hu.shape, spacing=SPACING, with_labels=True) as w:
            w.write(0, hu)
    with pytest.raises(ValueError, match="without labels"):
        with VolumeWriter(tmp_path / "w.zarr", hu.shape, spacing=SPACING) as w:
            w.write(0, hu, labels)
    assert os.listdir(tmp_path) == []


def test_existing_target_and_overwrite(tmp_path, volume):
    hu, _ = volume
    p = write_volume(tmp_path / "v.zarr", hu, spacing=SPACING)
    with pytest.raises(FileExistsError, match="already exists"):
        write_volume(p, hu, spacing=SPACING)
    with pytest.raises(FileExistsError):
        VolumeWriter(p, hu.shape, spacing=SPACING).__enter__()
    # a failing overwrite leaves the old store intact
    with pytest.raises(RuntimeError):
        with VolumeWriter(p, hu.shape, spacing=SPACING, overwrite=True) as w:
            w.write(0, np.zeros_like(hu))
            raise RuntimeError("fail")
    np.testing.assert_array_equal(open_volume(p).values, hu)
    write_volume(p, -hu, spacing=(2.0, 1.0, 1.0), overwrite=True)
    v = open_volume(p)
    np.testing.assert_array_equal(v.values, -hu)
    assert v.attrs["spacing"] == (2.0, 1.0, 1.0)
    assert os.listdir(tmp_path) == ["v.zarr"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"spacing": (1.0, 0.0, 1.0)}, "non-positive spacing"),
        ({"spacing": (1.0, -1.0, 1.0)}, "non-positive spacing"),
        ({"spacing": (1.0, 1.0)}, "3 entries"),
        ({"spacing": (1.0, float("nan"), 1.0)}, "finite"),
        ({"spacing": SPACING, "origin": (0, float("inf"), 0)}, "finite"),
        ({"spacing": SPACING, "attrs": {"position": "sitting"}}, "position"),
        ({"spacing": SPACING, "attrs": {"ground_truth": object()}}, "ground_truth"),
        ({"spacing": SPACING, "attrs": {"extra": {1, 2}}}, "JSON"),
    ],
)
def test_write_volume_bad_arguments(tmp_path, volume, kwargs, match):
    hu, _ = volume
    with pytest.raises(ValueError, match=match):
        write_volume(tmp_path / "v.zarr", hu, **kwargs)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "data, match",
    [
        (np.zeros((4, 5)), "3-D"),
        (np.full((2, 3, 4), np.nan), "NaN"),
        (np.full((2, 3, 4), 40000, dtype=np.int32), "int16 range"),
        (np.full((2, 3, 4), -40000.0), "int16 range"),
        (np.zeros((2, 3, 4), dtype=bool), "non-numeric"),
        (np.zeros((2, 3, 4), dtype=complex), "non-numeric"),
    ],
)
def test_write_volume_bad_data(tmp_path, data, match):
    with pytest.raises(ValueError, match=match):
        write_volume(tmp_path / "v.zarr", data, spacing=SPACING)
    assert os.listdir(tmp_path) == []


def test_to_int16_hu_rounding_and_limits():
    out = to_int16_hu(np.array([-1024.4, -0.6, 2.5, 3.5, 32767.0]))
    np.testing.assert_array_equal(out, [-1024, -1, 2, 4, 32767])  # round half to even
    assert out.dtype == np.int16
    np.testing.assert_array_equal(to_int16_hu(np.array([-32768, 32767], dtype=np.int64)), [-32768, 32767])
    with pytest.raises(ValueError, match="int16 range"):
        to_int16_hu(np.array([32768], dtype=np.int64))


# ---------------------------------------------------------------- refusing non-stores


def test_open_missing_path(tmp_path):
    with pytest.raises(FileNotFoundError):
        open_volume(tmp_path / "nope.zarr")


def test_open_plain_directory_and_file(tmp_path):
    (tmp_path / "d.zarr").mkdir()
    with pytest.raises(ValueError, match="not a zarr v3 volume store"):
        open_volume(tmp_path / "d.zarr")
    (tmp_path / "f.zarr").write_text("hello")
    with pytest.raises(ValueError, match="not a zarr v3 volume store"):
        open_volume(tmp_path / "f.zarr")
    (tmp_path / "g.zarr").mkdir()
    (tmp_path / "g.zarr" / "zarr.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable zarr v3 group"):
        read_attrs(tmp_path / "g.zarr")


def test_open_foreign_zarr_group(tmp_path):
    import zarr

    g = zarr.open_group(str(tmp_path / "other.zarr"), mode="w", zarr_format=3)
    g.create_array("0", shape=(2, 2, 2), dtype="int16")
    with pytest.raises(ValueError, match="not a ctc-cad volume store"):
        open_volume(tmp_path / "other.zarr")


def test_open_leftover_temporary(tmp_path, volume):
    hu, _ = volume
    p = write_volume(tmp_path / "v.zarr", hu, spacing=SPACING)
    leftover = tmp_path / ".v.zarr.tmp-0123456789abcdef0123456789abcdef"
    shutil.copytree(p, leftover)
    assert is_temporary_name(leftover)
    with pytest.raises(ValueError, match="unfinished temporary"):
        open_volume(leftover)


def test_open_incomplete_store(tmp_path, volume):
    # what a crashed writer would leave if the store were copied before completion
    hu, _ = volume
    p = write_volume(tmp_path / "v.zarr", hu, spacing=SPACING)
    meta = json.loads((p / "zarr.json").read_text())
    meta["attributes"]["ctc_cad"]["complete"] = False
    (p / "zarr.json").write_text(json.dumps(meta))
    for fn in (open_volume, open_labels, read_attrs):
        with pytest.raises(ValueError, match="incomplete"):
            fn(p)


def test_open_store_with_broken_ome(tmp_path, volume):
    hu, _ = volume
    p = write_volume(tmp_path / "v.zarr", hu, spacing=SPACING)
    meta = json.loads((p / "zarr.json").read_text())
    meta["attributes"]["ome"]["version"] = "0.4"
    (p / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="version"):
        open_volume(p)


# ---------------------------------------------------------------- atomic_directory


def test_atomic_directory_commit_and_rollback(tmp_path):
    target = tmp_path / "out"
    with atomic_directory(target) as tmp:
        assert tmp.parent == tmp_path and is_temporary_name(tmp) and tmp.is_dir()
        (tmp / "a.txt").write_text("1")
        assert not target.exists()
    assert (target / "a.txt").read_text() == "1"
    assert _leftovers(tmp_path) == []

    with pytest.raises(FileExistsError) as err:
        with atomic_directory(target):
            pass
    assert "\n" not in str(err.value)

    with pytest.raises(KeyError):
        with atomic_directory(target, overwrite=True) as tmp:
            (tmp / "b.txt").write_text("2")
            raise KeyError("x")
    assert sorted(os.listdir(target)) == ["a.txt"]
    assert _leftovers(tmp_path) == []

    with atomic_directory(target, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("2")
    assert sorted(os.listdir(target)) == ["b.txt"]
    assert os.listdir(tmp_path) == ["out"]


def test_atomic_directory_missing_parent(tmp_path):
    with pytest.raises(FileNotFoundError):
        with atomic_directory(tmp_path / "no" / "out"):
            pass


def test_atomic_directory_target_appears_meanwhile(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(FileExistsError):
        with atomic_directory(target) as tmp:
            (tmp / "a").write_text("new")
            target.mkdir()
            (target / "other").write_text("theirs")
    assert os.listdir(target) == ["other"]
    assert _leftovers(tmp_path) == []


def test_is_temporary_name():
    assert is_temporary_name(".v.zarr.tmp-" + "a" * 32)
    assert is_temporary_name("/x/.v.zarr.old-" + "0" * 32)
    assert not is_temporary_name("v.zarr")
    assert not is_temporary_name(".v.zarr.tmp-xyz")


def test_volume_writer_threaded_chunk_aligned_writes(tmp_path, volume):
    from concurrent.futures import ThreadPoolExecutor

    hu, labels = volume
    with VolumeWriter(
        tmp_path / "t.zarr", hu.shape, spacing=SPACING, with_labels=True, chunks=(4, 18, 23)
    ) as w:
        with ThreadPoolExecutor(4) as pool:
            list(pool.map(lambda z0: w.write(z0, hu[z0 : z0 + 4], labels[z0 : z0 + 4]), range(0, 37, 4)))
    np.testing.assert_array_equal(open_volume(tmp_path / "t.zarr").values, hu)
    np.testing.assert_array_equal(open_labels(tmp_path / "t.zarr").values, labels)


def test_volume_writer_write_outside_block(tmp_path, volume):
    hu, _ = volume
    w = VolumeWriter(tmp_path / "t.zarr", hu.shape, spacing=SPACING)
    with pytest.raises(ValueError, match="outside its 'with' block"):
        w.write(0, hu)
    assert os.listdir(tmp_path) == []
