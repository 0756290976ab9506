"""Fuzz test (hypothesis): mutate a store's metadata (group attributes, array metadata, raw JSON)
and chunk bytes, run the cohort, and check that the run either completes that dataset with
correct results (equal to the unchunked computation on what the store now says) or fails that
dataset with one line; that the other dataset is untouched; and that nothing outside --out
changes.

Bounded for CI (``CTC_CAD_FUZZ_EXAMPLES``, default 25 examples, well under 2 minutes on a busy
core); a longer search by hand: ``CTC_CAD_FUZZ_EXAMPLES=2000 python -m pytest tests/test_fuzz_hostile.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hostile_helpers import METHODS, chunk_files, make_cohort, reseal, snapshot
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import open_volume
from ctc_cad.tasks.pipeline import surface_curvature
from ctc_cad.workflows.cohort import run_cohort

EXAMPLES = int(os.environ.get("CTC_CAD_FUZZ_EXAMPLES", "25"))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    make_cohort(root / "data")
    ref = root / "ref"
    summary = run_cohort([root / "data"], ref, methods=METHODS, scheduler="synchronous", progress=False)
    assert summary["n_failed"] == 0
    return root


SPECIAL_STRINGS = ["../victim", "/tmp/victim", ".", "..", "a\nb", "S9", "", "summary.json", "x" * 300]
scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**63)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12)
    | st.sampled_from(SPECIAL_STRINGS)
)
json_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)
vectors = st.sampled_from(
    [
        [1.0, 0.9, 0.9],
        [0.5, 0.5, 0.5],
        [2.0, 1.5, 1.5],
        [1e5, 1e5, 1e5],
        [0, 1, 1],
        [-1, 1, 1],
        [1, 1],
        ["a", 1, 1],
    ]
)
ATTR_KEYS = [
    "dataset_id",
    "patient_id",
    "position",
    "ground_truth",
    "spacing",
    "origin",
    "complete",
    "integrity",
    "extra",
]
ARRAY_KEYS = ["shape", "data_type", "fill_value", "codecs", "chunk_grid", "chunk_key_encoding", "dimension_names",
              "zarr_format", "node_type", "attributes"]  # fmt: skip

mutations = st.one_of(
    st.tuples(st.just("attr"), st.sampled_from(ATTR_KEYS), json_values | vectors, st.booleans()),
    st.tuples(
        st.just("ome"), st.sampled_from(["version", "multiscales", "scale", "axes"]), json_values | vectors
    ),
    st.tuples(
        st.just("array"),
        st.sampled_from(ARRAY_KEYS),
        json_values
        | st.sampled_from([[100000, 100000, 100000], [41, 36, 36], [40, 36], [0, 36, 36], "uint8", "float64"])
        | st.just({"name": "regular", "configuration": {"chunk_shape": [8, 36, 36]}}),
        st.booleans(),
    ),
    st.tuples(
        st.just("chunk"),
        st.integers(0, 5),
        st.sampled_from(["overwrite", "truncate", "delete", "append", "swap"]),
        st.integers(0, 10**6),
        st.binary(min_size=1, max_size=32),
    ),
    st.tuples(
        st.just("raw"),
        st.sampled_from(["zarr.json", "0/zarr.json"]),
        st.integers(0, 10**6),
        st.binary(max_size=8),
    ),
)


def _set_path(meta: dict, kind: str, key: str, value) -> None:
    if kind == "attr":
        meta["attributes"]["ctc_cad"][key] = value
    elif key in ("scale", "axes"):
        image = meta["attributes"]["ome"]["multiscales"][0]
        if key == "axes":
            image["axes"] = value
        else:
            image["datasets"][0]["coordinateTransformations"][0]["scale"] = value
    else:
        meta["attributes"]["ome"][key] = value


def mutate(store: Path, m) -> None:
    kind = m[0]
    if kind in ("attr", "ome"):
        meta = json.loads((store / "zarr.json").read_text())
        _set_path(meta, kind, m[1], m[2])
        (store / "zarr.json").write_text(json.dumps(meta))
        if kind == "attr" and m[3] and m[1] != "integrity":
            _try_reseal(store)
    elif kind == "array":
        path = store / "0" / "zarr.json"
        meta = json.loads(path.read_text())
        meta[m[1]] = m[2]
        path.write_text(json.dumps(meta))
        if m[3]:
            _try_reseal(store)
    elif kind == "chunk":
        files = chunk_files(store)
        f = files[m[1] % len(files)]
        raw = bytearray(f.read_bytes())
        action, offset, data = m[2], m[3] % len(raw), m[4]
        if action == "overwrite":
            raw[offset : offset + len(data)] = bytes(
                b ^ (d | 1) for b, d in zip(raw[offset:], data, strict=False)
            )
            f.write_bytes(bytes(raw))
        elif action == "truncate":
            f.write_bytes(bytes(raw[:offset]))
        elif action == "delete":
            f.unlink()
        elif action == "append":
            f.write_bytes(bytes(raw) + data)
        else:
            other = files[(m[1] + 1) % len(files)]
            a, b = f.read_bytes(), other.read_bytes()
            f.write_bytes(b)
            other.write_bytes(a)
    else:
        path = store / m[1]
        raw = path.read_bytes()
        offset = m[2] % (len(raw) + 1)
        path.write_bytes(raw[:offset] + m[3] + raw[offset + len(m[3]) :])


def _try_reseal(store: Path) -> None:
    try:
        reseal(store)  # a hostile store that keeps its integrity record consistent
    except Exception:  # noqa: BLE001 - the mutation made the metadata unreadable: leave it so
        pass


def _reference(store: Path) -> dict:
    vol = open_volume(store)
    return surface_curvature(
        vol.values, spacing=vol.attrs["spacing"], origin=vol.attrs["origin"], methods=METHODS
    )


@settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(m=mutations)
def test_fuzzed_store_completes_correctly_or_fails_that_dataset(base, m):
    import xarray as xr

    work = Path(tempfile.mkdtemp(dir=base))
    try:
        data, out, victim = work / "data", work / "out", work / "victim"
        shutil.copytree(base / "data", data)
        victim.mkdir()
        (victim / "keep.txt").write_text("the user's file\n")
        out.mkdir()
        shutil.copytree(base / "ref" / "S1", out / "S1")  # complete and current: must be skipped
        s1_before = snapshot(out / "S1")
        mutate(data / "S0.zarr", m)
        outside_before = {k: v for k, v in snapshot(work).items() if not k.startswith("out")}

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            summary = run_cohort([data], out, methods=METHODS, scheduler="synchronous", progress=False)

        assert {k: v for k, v in snapshot(work).items() if not k.startswith("out")} == outside_before
        ds = summary["datasets"]
        assert ds["S1"]["status"] == "skipped" and snapshot(out / "S1") == s1_before
        others = [k for k in ds if k != "S1"]
        assert len(others) == 1, ds
        entry = ds[others[0]]
        event(f"{m[0]}: {entry['status']}")  # the mix shows with --hypothesis-show-statistics
        if entry["status"] == "failed":
            assert entry["error"] and "\n" not in entry["error"] and str(work) not in entry["error"]
            assert not (out / others[0]).exists() or others[0] == "S1"
        else:
            assert entry["status"] == "complete", entry
            ref = _reference(data / "S0.zarr")
            with xr.open_zarr(out / others[0] / rs.CURVATURE) as got:
                np.testing.assert_allclose(
                    np.stack([got["z"], got["y"], got["x"]], axis=1), ref["verts"], atol=1e-9
                )
                for key in ("k1", "k2", "H", "K"):
                    np.testing.assert_allclose(
                        got[key].sel(estimator=METHODS).values, ref[METHODS][key], rtol=1e-9, atol=1e-12,
                        equal_nan=True,
                    )  # fmt: skip
    finally:
        shutil.rmtree(work, ignore_errors=True)
