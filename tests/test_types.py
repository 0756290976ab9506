"""The typed stage results (tasks/types.py) and the shared checks (tasks/validate.py)."""

import pickle

import numpy as np
import pytest
from skimage.measure import marching_cubes

from ctc_cad.tasks import neighbourhood, pipeline, validate
from ctc_cad.tasks.candidates import find_candidates, select_min_vertices
from ctc_cad.tasks.evaluation import cohort_metrics, method_metrics, operating_point
from ctc_cad.tasks.types import CandidateTable, CohortMetrics, CurvatureTable, SurfaceMesh


def _sphere_mesh(r=8.0):
    """Marching-cubes sphere of radius r mm seen from inside (normals toward the centre)."""
    g = np.arange(-r - 3, r + 4, 1.0)
    zz, yy, xx = np.meshgrid(g, g, g, indexing="ij")
    verts, faces, _, _ = marching_cubes(np.sqrt(zz**2 + yy**2 + xx**2), level=r, spacing=(1.0, 1.0, 1.0))
    verts = verts + g[0]
    normals = -verts / np.linalg.norm(verts, axis=1, keepdims=True)
    return SurfaceMesh(verts=verts, faces=faces, normals=normals)


def _count_adjacency_calls(monkeypatch):
    calls = []
    real = neighbourhood.mesh_adjacency

    def counting(faces, n_vertices):
        calls.append(n_vertices)
        return real(faces, n_vertices)

    monkeypatch.setattr(neighbourhood, "mesh_adjacency", counting)
    return calls


def test_adjacency_is_built_once_per_mesh_and_shared_by_estimators(monkeypatch):
    calls = _count_adjacency_calls(monkeypatch)
    mesh = _sphere_mesh()
    tables = [pipeline.estimate(mesh, m) for m in ("quadratic@3", "two-stage@4/3", "adaptive@6")]
    assert calls == [mesh.n_vertices]  # three estimators, one build
    indptr, indices = mesh.adjacency
    ref = neighbourhood.mesh_adjacency(mesh.faces, mesh.n_vertices)
    np.testing.assert_array_equal(indptr, ref[0])
    np.testing.assert_array_equal(indices, ref[1])
    # and it is the curvature the array form gives (inside a sphere of 8 mm: H = 1/8)
    for t in tables:
        assert isinstance(t, CurvatureTable)
        assert abs(np.nanmedian(t.H) - 1 / 8.0) < 0.01
    legacy = pipeline.estimate(mesh.verts, mesh.normals, mesh.faces, "quadratic@3")
    np.testing.assert_array_equal(legacy.H, tables[0].H)
    assert legacy.method == "quadratic@3" and sorted(legacy) == sorted(tables[0])


def test_surface_mesh_pickles_with_its_arrays_and_adjacency():
    mesh = _sphere_mesh(5.0)
    _ = mesh.adjacency  # built before pickling
    back = pickle.loads(pickle.dumps(mesh))
    for k in ("verts", "faces", "normals"):
        np.testing.assert_array_equal(back[k], mesh[k])
        assert back[k].dtype == mesh[k].dtype
    np.testing.assert_array_equal(back.adjacency[1], mesh.adjacency[1])
    assert sorted(back) == ["faces", "normals", "verts"]  # optional fields left None are no keys


def test_curvature_and_candidate_tables_pickle_and_read_as_the_former_dicts():
    mesh = _sphere_mesh()
    t = pipeline.estimate(mesh, "two-stage")
    back = pickle.loads(pickle.dumps(t))
    assert back.method == "two-stage" and list(back) == list(t)
    np.testing.assert_array_equal(back["k1"], t.k1)
    assert set(t.extras) == set(t) - {"k1", "k2", "H", "K"}
    assert "seeds" in t and "seeds" not in t.drop("seeds")
    # a polyp-like window that takes the whole sphere (H = -1/8 mm^-1 with the sign flipped)
    cand = find_candidates(mesh.verts, mesh.faces, -t.H, -t.k2, -t.k1, si_max=2.0)
    assert isinstance(cand, CandidateTable) and cand.n_rows == 1
    assert (cand.labels == 0).sum() == cand.n_vertices[0]
    np.testing.assert_allclose(cand.centroids[0], mesh.verts.mean(axis=0), atol=1e-9)
    c2 = pickle.loads(pickle.dumps(cand))
    np.testing.assert_array_equal(c2.labels, cand.labels)
    assert {**cand}.keys() == set(cand)
    none = select_min_vertices(cand, int(cand.n_vertices[0]) + 1)
    assert isinstance(none, CandidateTable) and none.n_rows == 0 and (none.labels == -1).all()


def _metrics_inputs():
    gt = {
        "a": {
            "patient_id": "p",
            "position": "supine",
            "polyps": [{"polyp_id": "q", "centre_mm": (0, 0, 0), "diameter_mm": 8}],
        },
        "b": {
            "patient_id": "p",
            "position": "prone",
            "polyps": [{"polyp_id": "q", "centre_mm": (0, 0, 0), "diameter_mm": 8}],
        },
    }
    tables = {
        "a": {"n_vertices": np.array([12, 20]), "polyp_id": ["q", ""], "fp_source": ["", "fold"]},
        "b": {"n_vertices": np.array([9]), "polyp_id": [""], "fp_source": ["stool"]},
    }
    return tables, gt


def test_cohort_metrics_round_trip_and_json_form():
    import json

    tables, gt = _metrics_inputs()
    m = method_metrics(tables, gt)
    d = cohort_metrics(tables, gt)
    assert isinstance(m, CohortMetrics) and isinstance(d, dict)
    assert list(d) == list(m.to_dict()) and d["fp_sources"]["fold"].tolist() == m.fp_sources["fold"].tolist()
    # found for N <= 12 only (the polyp's largest cluster): 4 of the 8 thresholds 9..16
    assert m.found.tolist() == [1, 1, 1, 1, 0, 0, 0, 0]
    assert m.best_n == {"p/q": {"supine": 12, "prone": 0}}
    # summary.json writes NaN as null; from_dict reads it back
    from ctc_cad.storage.results import _clean

    js = json.loads(json.dumps(_clean(d)))
    back = CohortMetrics.from_dict(js)
    np.testing.assert_array_equal(back.fp_per_dataset, m.fp_per_dataset)
    assert back.by_size["medium"].found.tolist() == m.by_size["medium"].found.tolist()
    assert np.isnan(back.by_size["small"].sensitivity).all()  # no small polyp: NaN, not null
    assert operating_point(back, target_sensitivity=1.0) == operating_point(d, target_sensitivity=1.0)
    assert pickle.loads(pickle.dumps(m)).to_dict().keys() == d.keys()
    # operating points (tasks.evaluation): both at the highest sensitivity both reach, 1/1 at N <= 12
    from ctc_cad.tasks.evaluation import common_target_sensitivity, operating_thresholds

    assert common_target_sensitivity({"a": js, "b": m}) == 1.0
    assert operating_thresholds({"a": js, "b": m}) == {"a": 12, "b": 12}
    # a method that finds nothing pulls the common target to 0: every N reaches it, the largest wins
    nothing = method_metrics({k: {**t, "polyp_id": [""] * len(t["polyp_id"])} for k, t in tables.items()}, gt)
    assert common_target_sensitivity({"a": m, "none": nothing}) == 0.0
    assert operating_thresholds({"a": m, "none": nothing}) == {"a": 16, "none": 16}
    with pytest.raises(ValueError, match="lack"):
        CohortMetrics.from_dict({"n": [9]})


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: SurfaceMesh(verts=np.zeros((3, 2)), faces=[[0, 1, 2]], normals=np.zeros((3, 3))),
            "verts must",
        ),
        (
            lambda: SurfaceMesh(verts=np.full((3, 3), np.nan), faces=[[0, 1, 2]], normals=np.ones((3, 3))),
            "verts contains",
        ),
        (
            lambda: SurfaceMesh(verts=np.eye(3), faces=[[0, 1, 3]], normals=np.eye(3)),
            "faces index vertices outside 0..2",
        ),
        (
            lambda: SurfaceMesh(verts=np.eye(3), faces=[[0.0, 1, 2]], normals=np.eye(3)),
            "faces must be integer",
        ),
        (lambda: SurfaceMesh(verts=np.eye(3), faces=[[0, 1, 2]], normals=np.eye(3)[:2]), "normals must"),
        (lambda: CurvatureTable("kernel", {"k1": np.zeros(2), "k2": np.zeros(2), "H": np.zeros(2)}), "lack"),
        (
            lambda: CurvatureTable("kernel", {k: np.zeros(2 + (k == "K")) for k in ("k1", "k2", "H", "K")}),
            "rows",
        ),
        (lambda: validate.volume3d(np.zeros((3, 3)), name="hu"), "hu must be a 3-D"),
        (
            lambda: validate.volume3d(np.zeros((2, 2, 2), dtype=complex), numeric=True),
            "volume must be a real",
        ),
        (lambda: validate.spacing3((1.0, 0.0, 1.0)), "spacing must be 3 positive"),
        (lambda: validate.spacing3((1.0, np.inf, 1.0)), "spacing must be 3 positive"),
        (lambda: validate.spacing3("abc"), "spacing must"),
        (lambda: validate.origin3((0.0, 1.0)), "origin must be 3 finite"),
        (lambda: validate.faces3(np.zeros((2, 4), dtype=int)), r"faces must have shape \(F, 3\)"),
        (lambda: validate.per_vertex(np.zeros(3), 4, name="H"), r"H must have shape \(4,\) to match verts"),
    ],
)
def test_validation_errors_name_the_argument(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_validators_return_what_callers_compute_in():
    assert validate.spacing3(np.array([1, 2, 3])) == (1.0, 2.0, 3.0)
    assert validate.faces3([]).shape == (0, 3)
    f = validate.faces3(np.array([[0, 1, 2]], dtype=np.int32), 3)
    assert f.dtype == np.int64 and f.flags.c_contiguous


def test_dataset_graph_builds_each_chunks_adjacency_once_for_all_estimators(tmp_path, monkeypatch):
    import dask

    from ctc_cad.tasks.methods import parse_methods
    from ctc_cad.workflows import dataset as ds_graph
    from ctc_cad.workflows.synth import synth_cohort

    store = sorted(synth_cohort(tmp_path / "data", patients=1, seed=5, scale="test"))[0]
    calls = _count_adjacency_calls(monkeypatch)
    monkeypatch.setattr(ds_graph, "_warm_up", lambda *args: None)  # (its own small surface's)
    estimators = parse_methods("quadratic@3,two-stage,adaptive@6")
    graph = ds_graph.dataset_graph(store, tmp_path / "out" / "d", estimators, n_chunks=3)
    (record,) = dask.compute(graph, scheduler="synchronous")
    assert record["status"] == "complete", record
    # three chunks, three estimators each: one build per chunk (the part's SurfaceMesh keeps it)
    assert len(calls) == 3, calls
