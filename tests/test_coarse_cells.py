"""The whole mesh's coarse cells handed to mesh chunks (tasks.adaptive.coarse_cells).

With them a chunk's halo need only cover what the vertex level reads
(``Estimator.vertex_radius_mm``); the results must still be the whole mesh's.
"""

import pickle

import numpy as np
import pytest
from chunk_helpers import chunk_parts, chunked_estimate
from skimage.measure import marching_cubes

from ctc_cad.tasks.adaptive import (
    ADAPTIVE_DEFAULTS,
    CoarseCells,
    _coarse_cells,
    adaptive_curvature,
    coarse_cells,
    oriented_mesh_normals,
)
from ctc_cad.tasks.methods import parse_estimator
from ctc_cad.tasks.neighbourhood import mesh_adjacency
from ctc_cad.tasks.pipeline import estimate
from ctc_cad.tasks.surface import mesh_vertex_normals


@pytest.fixture(scope="module")
def tube():
    """A lumen of radius 9 mm, 50 mm long (its wall a coarse-level fit, r = 0.8 * 9 > 5 mm),
    with three 3 mm polyps (vertex-level fits, and the PSF correction's Hessian discs)."""
    h = 0.7
    gz, gy = np.arange(-25.0, 25.01, h), np.arange(-10.5, 10.51, h)
    Z, Y, X = np.meshgrid(gz, gy, gy, indexing="ij")
    sd = np.sqrt(Y**2 + X**2) - 9.0  # < 0 in the lumen
    for z0, ang in ((-14.0, 0.3), (1.0, 2.4), (15.0, 4.1)):
        c = np.array([z0, 9.0 * np.sin(ang), 9.0 * np.cos(ang)])
        ball = np.sqrt((Z - c[0]) ** 2 + (Y - c[1]) ** 2 + (X - c[2]) ** 2) - 3.0
        sd = np.maximum(sd, -ball)  # the polyp's tissue taken out of the lumen
    v, f, _, _ = marching_cubes(sd, 0.0, spacing=(h,) * 3)
    v = v.astype(np.float64) + np.array([gz[0], gy[0], gy[0]])
    f = f.astype(np.int64)
    n = mesh_vertex_normals(v, f)
    n[np.sum(n * -sd_gradient(v), axis=1) < 0] *= -1  # into the lumen
    return v, f, n


def sd_gradient(v):
    # the tube's outward radial direction (enough to orient the normals into the lumen)
    r = np.zeros_like(v)
    r[:, 1:] = v[:, 1:]
    return r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)


@pytest.mark.parametrize("numbering", ["marching cubes", "shuffled"])
def test_cells_from_the_faces_equal_the_estimators_own(tube, numbering):
    """``coarse_cells`` (cell graph from the faces' sides) is bit for bit what the estimator
    makes from the adjacency, whatever the numbering and the face order."""
    v, f, n = tube
    if numbering == "shuffled":
        rng = np.random.default_rng(7)
        perm = rng.permutation(len(v))
        inv = np.argsort(perm)
        v, n, f = v[perm], n[perm], np.roll(inv[f][rng.permutation(len(f))], 1, axis=1)
    ip, ix = mesh_adjacency(f, len(v))
    ref = _coarse_cells(v, ip, ix, oriented_mesh_normals(v, f, n), n, ADAPTIVE_DEFAULTS["cell_mm"])
    got = coarse_cells(v, n, f)
    assert got.cell_mm == ADAPTIVE_DEFAULTS["cell_mm"] and got.n_vertices == len(v)
    names = ("cell", "centroid", "aggregates", "ct normal", "indptr", "indices")
    for name, a, b in zip(names, got.parts, ref, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        assert np.array_equal(*(np.ascontiguousarray(x).view(np.uint8) for x in (a, b))), name
    assert len(ref[1]) > 300 and len(ref[5]) > 4 * len(ref[1])  # many cells, several neighbours each


@pytest.mark.parametrize("method", ["adaptive", "adaptive-psf"])
def test_chunks_with_the_whole_meshs_cells_equal_the_whole_mesh(tube, method):
    v, f, n = tube
    est = parse_estimator(method)
    kw = {"psf_sigma_mm": 0.7} if est.psf else {}
    whole = estimate(v, n, f, est, **kw)
    r = np.asarray(whole["radius"])
    assert (r > ADAPTIVE_DEFAULTS["r_fine"]).mean() > 0.5 and (r <= ADAPTIVE_DEFAULTS["r_fine"]).sum() > 100
    # the smaller halo is real: every chunk misses a part of the mesh the cells' reach covers
    parts = chunk_parts(v, f, est, n_chunks=5, shared_cells=True)
    assert len(parts) == 5 and max(len(p["vertex_ids"]) for p in parts) < 0.8 * len(v)
    assert est.vertex_radius_mm < 0.5 * est.radius_mm
    merged = chunked_estimate(v, n, f, est, n_chunks=5, shared_cells=True, **kw)
    wide = chunked_estimate(v, n, f, est, n_chunks=5, **kw)  # each chunk its own cells
    for key in ("k1", "k2", "H", "K"):
        np.testing.assert_array_equal(merged[key], wide[key])  # the same chunks' seeds: bit for bit
        # (the whole mesh to rounding: the coarse fit sums the seeds a cell shares at once)
        np.testing.assert_allclose(merged[key], whole[key], rtol=1e-10, atol=1e-12, equal_nan=True)
    assert np.isfinite(whole["H"]).mean() > 0.99


def test_the_small_halo_needs_the_shared_cells(tube):
    """Control: the same chunks making their own cells read the coarse level wrong near their
    edges, so the test above can fail."""
    v, f, n = tube
    est = parse_estimator("adaptive")
    whole = estimate(v, n, f, est)["H"]
    ids, vals = [], []
    for p in chunk_parts(v, f, est, n_chunks=5, shared_cells=True):
        ids.append(p["own_ids"])
        vals.append(estimate(v[p["vertex_ids"]], n[p["vertex_ids"]], p["faces"], est, seeds=p["own"])["H"])
    own = np.full(len(v), np.nan)
    for i, h in zip(ids, vals, strict=True):
        own[i] = h
    assert np.mean(np.abs(own - whole) > 1e-9) > 0.01


@pytest.mark.parametrize("seed", range(6))
def test_cell_graph_of_odd_meshes(seed):
    """Degenerate faces (a repeated corner), duplicated and non-manifold faces, boundary edges
    and vertices no face uses: the faces' cell graph is still the adjacency's."""
    rng = np.random.default_rng(seed)
    V = 400
    v = rng.uniform(0.0, 12.0, (V, 3))
    n = rng.normal(size=(V, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    f = rng.integers(0, V - 40, (700, 3))  # the last 40 vertices in no face
    f[:30, 2] = f[:30, 0]  # degenerate
    f = np.concatenate([f, f[30:60], f[60:70, ::-1]])  # duplicated, and reversed
    ip, ix = mesh_adjacency(f, V)
    ref = _coarse_cells(v, ip, ix, oriented_mesh_normals(v, f, n), n, ADAPTIVE_DEFAULTS["cell_mm"])
    got = coarse_cells(v, n, f)
    for a, b in zip(got.parts[4:], ref[4:], strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(ref[5]) > 100


def test_one_cells_task_per_dataset_shared_by_the_adaptive_chunks(tmp_path):
    from ctc_cad.tasks.methods import parse_methods
    from ctc_cad.workflows.dataset import dataset_graph
    from ctc_cad.workflows.synth import synth_cohort

    store = sorted(synth_cohort(tmp_path / "data", patients=1, seed=11, scale="test"))[0]

    def keys(methods):
        g = dataset_graph(store, tmp_path / "g", parse_methods(methods), finish=False, n_chunks=3)
        deps: dict = {}
        for m in g["merged"].values():
            deps.update(m.__dask_graph__().get_all_dependencies())
        return {str(k): {str(d) for d in ds} for k, ds in deps.items()}

    deps = keys("kernel,adaptive,adaptive-psf@8")
    cells = [k for k in deps if k.startswith("cells-") and not k.startswith("cells-seconds-")]
    assert len(cells) == 1
    assert any(d.startswith("warm-") for d in deps[cells[0]])  # after the warm-up, as the split
    for name, uses in (("kernel", False), ("adaptive", True), ("adaptive-psf@8", True)):
        chunks = [k for k in deps if k.startswith(f"curvature-{name}-g-")]
        assert len(chunks) == 3 and all((cells[0] in deps[k]) == uses for k in chunks), name
    assert not any(k.startswith("cells-") for k in keys("kernel,two-stage"))


def test_cells_are_checked_and_travel(tube):
    v, f, n = tube
    cells = coarse_cells(v, n, f)
    ip, ix = mesh_adjacency(f, len(v))
    sub = cells.of(np.arange(10, 50))
    assert sub.n_vertices == 40 and sub.graph is cells.graph
    np.testing.assert_array_equal(sub.parts[0], cells.parts[0][10:50])
    with pytest.raises(ValueError, match="describe 40 vertices"):
        adaptive_curvature(v, n, ip, ix, faces=f, cells=sub)
    with pytest.raises(ValueError, match="cell_mm"):
        adaptive_curvature(v, n, ip, ix, faces=f, cells=cells, cell_mm=2.5)
    with pytest.raises(TypeError, match="CoarseCells"):
        adaptive_curvature(v, n, ip, ix, faces=f, cells=cells.parts)
    with pytest.raises(ValueError, match="vertex_ids"):
        cells.of([len(v)])
    with pytest.raises(ValueError, match="cell_mm"):
        coarse_cells(v, n, f, cell_mm=0.0)
    with pytest.raises(ValueError, match="integer"):
        coarse_cells(v, n, f.astype(float))
    with pytest.raises(ValueError, match="coarse cells are for adaptive"):
        estimate(v, n, f, "two-stage", cells=cells)
    # pickled to a cluster's workers and back: the same fit, bit for bit
    back = pickle.loads(pickle.dumps(cells))
    assert isinstance(back, CoarseCells) and back.cell_mm == cells.cell_mm
    seeds = np.arange(0, len(v), 97)
    a = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, cells=cells)["H"]
    b = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, cells=back)["H"]
    c = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f)["H"]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
