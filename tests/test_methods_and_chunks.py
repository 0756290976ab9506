"""Estimator names, and mesh chunks with halos: chunked curvature equals the whole mesh's."""

import numpy as np
import pytest
from skimage.measure import marching_cubes

from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.methods import parse_estimator, parse_methods
from ctc_cad.tasks.pipeline import estimate


def test_parse_estimators():
    e = parse_estimator("two-stage@6/3")
    assert (e.kind, e.model, e.r1, e.r2) == ("two-stage", "quadratic", 6.0, 3.0)
    e = parse_estimator("two-stage-spline")
    assert (e.model, e.r1, e.r2) == ("spline", 5.0, 3.0)
    e = parse_estimator("spline@3")
    assert (e.kind, e.model, e.r1) == ("patch", "spline", 3.0)
    assert parse_estimator("kernel").radius_mm == 0.0
    e = parse_estimator("adaptive")
    # the halo covers the coarse cells around the largest patch (10 mm)
    assert e.kind == "adaptive" and e.r1 == 10.0 and e.radius_mm > 10.0 + 3 * 1.9
    assert parse_estimator("adaptive@6").radius_mm < e.radius_mm
    assert parse_estimator("normal-fit@3").radius_mm == 3.0
    assert [m.name for m in parse_methods("kernel, two-stage")] == ["kernel", "two-stage"]


@pytest.mark.parametrize(
    "bad", ["foo", "kernel@3", "two-stage@3/5", "spline@x", "two-stage@5", "", "kernel,kernel", "adaptive@2"]
)
def test_parse_rejects(bad):
    with pytest.raises(ValueError):
        parse_methods(bad)


def _ellipsoid_mesh():
    # an ellipsoidal air cavity-ish surface: curvature varies, so equality is a real check
    zz, yy, xx = np.mgrid[-14:15, -20:21, -17:18].astype(float)
    f = (zz / 11.0) ** 2 + (yy / 17.0) ** 2 + (xx / 14.0) ** 2
    verts, faces, _, _ = marching_cubes(f, level=1.0, spacing=(1.0, 1.0, 1.0))
    n = verts - verts.mean(axis=0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return verts.astype(np.float64), faces.astype(np.int64), n


def _owners(verts, how, n):
    """(owner, n_chunks) by the balanced k-d split into n chunks, or a spatial grid of edge n mm."""
    if how == "balanced":
        return meshchunks.balanced_owner(verts, n), n
    lo, hi = verts.min(0), verts.max(0)
    counts = np.maximum(1, np.ceil((hi - lo) / n)).astype(int)
    return meshchunks.grid_owner(verts, lo, chunk_mm=float(n), counts=counts), int(np.prod(counts))


@pytest.mark.parametrize("how,n", [("balanced", 5), ("balanced", 16), ("grid", 9.0)])
def test_split_owns_each_vertex_once(how, n):
    verts, faces, _ = _ellipsoid_mesh()
    owner, n_chunks = _owners(verts, how, n)
    parts = meshchunks.split_mesh(verts, faces, owner, n_chunks=n_chunks, halo_mm=6.0)
    assert len(parts) == n_chunks
    owned = np.concatenate([p["own_ids"] for p in parts])
    assert np.array_equal(np.sort(owned), np.arange(len(verts)))
    for p in parts:
        # relabelling keeps global order, and own vertices are in the submesh
        assert np.all(np.diff(p["vertex_ids"]) > 0)
        assert np.array_equal(p["vertex_ids"][p["own"]], p["own_ids"])
    if how == "balanced":
        sizes = [len(p["own_ids"]) for p in parts]
        assert max(sizes) - min(sizes) <= 1


@pytest.mark.parametrize(
    "method", ["spline", "two-stage", "quadratic@3", "adaptive", "adaptive@6", "normal-fit@3"]
)
@pytest.mark.parametrize("how,n", [("balanced", 2), ("balanced", 7), ("balanced", 16), ("grid", 13.0)])
def test_chunked_patch_curvature_equals_whole_mesh(method, how, n):
    verts, faces, normals = _ellipsoid_mesh()
    est = parse_estimator(method)
    whole = estimate(verts, normals, faces, est)
    owner, n_chunks = _owners(verts, how, n)

    def chunked(halo_mm):
        parts = meshchunks.split_mesh(verts, faces, owner, n_chunks=n_chunks, halo_mm=halo_mm)
        ids, vals = [], []
        for p in parts:
            if len(p["own"]):
                ids.append(p["own_ids"])
                vals.append(
                    estimate(
                        verts[p["vertex_ids"]], normals[p["vertex_ids"]], p["faces"], est, seeds=p["own"]
                    )
                )
        return meshchunks.merge_chunk_values(len(verts), ids, vals)

    merged = chunked(est.radius_mm + 1.0)
    for key in ("k1", "k2", "H", "K"):
        np.testing.assert_allclose(merged[key], whole[key], rtol=1e-10, atol=1e-12, equal_nan=True)
    # the halo matters: without it the chunk borders differ (so this test can fail)
    if n == 7:
        bad = chunked(0.0)
        assert not np.allclose(bad["H"], whole["H"], equal_nan=True)


def test_merge_rejects_missing_or_double_vertices():
    with pytest.raises(ValueError):
        meshchunks.merge_chunk_values(3, [np.array([0, 1])], [{"H": np.zeros(2)}])
    with pytest.raises(ValueError):
        meshchunks.merge_chunk_values(
            2, [np.array([0, 1]), np.array([1])], [{"H": np.zeros(2)}, {"H": np.zeros(1)}]
        )
