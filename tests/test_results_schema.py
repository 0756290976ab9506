"""storage.results owns the curvature.zarr and candidates.csv schema: write and read back."""

import json
import warnings

import numpy as np
import pytest
import xarray as xr

from ctc_cad.storage import results as rs
from ctc_cad.tasks.candidates import ROW_COLUMNS


def _values(nv, rng):
    base = {k: rng.normal(size=nv) for k in ("k1", "k2", "H", "K")}
    kernel = dict(base, grad_norm=rng.random(nv))
    two = dict(base, fit_error=rng.random(nv), flag=rng.integers(0, 32, nv).astype(np.uint8))
    two["stage"] = np.ones(nv, np.uint8)
    two["seeds"] = np.arange(nv)  # chunk bookkeeping: never written
    return {"kernel": kernel, "two-stage": two}


def test_curvature_round_trip_dtypes_and_attrs(tmp_path):
    rng = np.random.default_rng(1)
    nv = 50
    verts, normals = rng.normal(size=(nv, 3)), rng.normal(size=(nv, 3))
    values = _values(nv, rng)
    nb = rng.random(nv) < 0.2
    ds = rs.curvature_dataset(
        estimators=["kernel", "two-stage"],
        verts=verts,
        normals=normals,
        values=values,
        near_boundary=nb,
        attrs={"dataset_id": "d1"},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no unstable-dtype (FixedLengthUTF32) or other warning
        rs.write_curvature(tmp_path / "curvature.zarr", ds)
        back = rs.read_curvature(tmp_path)
    meta = json.loads((tmp_path / "curvature.zarr" / "estimator" / "zarr.json").read_text())
    assert meta["data_type"] == "string"  # variable-length UTF-8, a zarr v3 data type
    assert list(back["estimator"].values) == ["kernel", "two-stage"]
    np.testing.assert_array_equal(back["H"].sel(estimator="two-stage").values, values["two-stage"]["H"])
    np.testing.assert_array_equal(np.stack([back["z"], back["y"], back["x"]], axis=1), verts)
    np.testing.assert_array_equal(np.stack([back["nz"], back["ny"], back["nx"]], axis=1), normals)
    assert back["near_boundary"].dtype == np.int8
    np.testing.assert_array_equal(back["near_boundary"].values, nb.astype(np.int8))
    # integer flags stay integers; where an estimator has none they are -1, documented
    assert back["flag"].dtype == np.int32 and back["flag"].attrs["not_applicable"] == -1
    np.testing.assert_array_equal(back["flag"].sel(estimator="kernel").values, -1)
    np.testing.assert_array_equal(back["flag"].sel(estimator="two-stage").values, values["two-stage"]["flag"])
    assert np.all(np.isnan(back["grad_norm"].sel(estimator="two-stage").values))
    assert "seeds" not in back
    for v in back.variables:  # data variables and coordinates alike
        assert "long_name" in back[v].attrs, v
    assert back["H"].attrs["units"] == "mm^-1" and back["K"].attrs["units"] == "mm^-2"
    # positions are coordinates along vertex, in mm; no dataset-wide unit that would be wrong for them
    for c in "zyx":
        assert c in back.coords and c not in back.data_vars, c
        assert back[c].dims == ("vertex",) and back[c].attrs["units"] == "mm"
        assert back[c].attrs["long_name"] == f"vertex position {c} (volume frame)"
        assert back[f"n{c}"].attrs["units"] == "1" and f"n{c}" in back.data_vars
    assert "units" not in back.attrs
    assert back["fit_error"].attrs["units"] == "mm" and back["grad_norm"].attrs["units"] == "HU mm^-1"
    # the coordinates travel with every selection, as xarray users expect
    sel = back["H"].sel(estimator="kernel")
    np.testing.assert_array_equal(sel["z"].values, verts[:, 0])
    np.testing.assert_array_equal(back["H"].isel(vertex=7)["x"].values, verts[7, 2])
    assert back.attrs["dataset_id"] == "d1" and "lumen" in back.attrs["convention"]
    # xarray reads it without our helper, as the README promises
    with xr.open_zarr(tmp_path / "curvature.zarr") as ds2:
        assert ds2["H"].sel(estimator="kernel").shape == (nv,)


def test_curvature_dataset_rejects_bad_input():
    rng = np.random.default_rng(2)
    values = _values(5, rng)
    with pytest.raises(ValueError, match="no curvature values"):
        rs.curvature_dataset(
            estimators=["kernel", "spline"], verts=np.zeros((5, 3)), normals=np.zeros((5, 3)), values=values
        )
    with pytest.raises(ValueError, match="shape"):
        rs.curvature_dataset(
            estimators=["kernel"],
            verts=np.zeros((5, 3)),
            normals=np.zeros((5, 3)),
            values={"kernel": dict(values["kernel"], H=np.zeros(4))},
        )


def test_candidate_columns_are_the_rows_of_the_task():
    from ctc_cad.tasks.features import FEATURE_NAMES
    from ctc_cad.tasks.matching import MATCH_FEATURES

    n = len(ROW_COLUMNS)
    assert list(ROW_COLUMNS) == rs.CANDIDATE_COLUMNS[:n]
    assert rs.CANDIDATE_COLUMNS[n:] == [f for f in FEATURE_NAMES if f not in ROW_COLUMNS] + [
        *MATCH_FEATURES,
        "score",
        "detected",
        "mark",
    ]
