"""Tests for tasks/neighbourhood.py: edge graph and PGD / geodesic / ball neighbourhoods."""

import math
from collections import deque

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from skimage.measure import marching_cubes

from ctc_cad.tasks import neighbourhood as nbm
from ctc_cad.tasks.neighbourhood import (
    Neighbourhoods,
    euclidean_ball_neighbourhood,
    geodesic_neighbourhood,
    iter_neighbourhoods,
    mesh_adjacency,
    neighbourhood_sizes,
    pseudo_geodesic_neighbourhood,
    seed_batches,
    truncate_neighbourhoods,
)

# ----------------------------------------------------------------------------
# fixtures and references


@pytest.fixture(scope="module")
def sphere():
    """Marching-cubes sphere, R = 11 mm at 0.7 mm voxels (~4700 vertices)."""
    g = np.mgrid[-14:14:0.7, -14:14:0.7, -14:14:0.7]
    vol = np.sqrt((g**2).sum(0))
    verts, faces, _, _ = marching_cubes(vol, 11.0, spacing=(0.7, 0.7, 0.7))
    verts = verts.astype(np.float64)
    indptr, indices = mesh_adjacency(faces, verts.shape[0])
    return verts, faces, indptr, indices


def edge_weight_matrix(verts, indptr, indices):
    rows = np.repeat(np.arange(verts.shape[0]), np.diff(indptr))
    w = np.linalg.norm(verts[rows] - verts[indices], axis=1)
    assert np.all(w > 0)  # csgraph would read a zero weight as "no edge"
    return sp.csr_matrix((w, indices, indptr), shape=(verts.shape[0],) * 2)


def _edge(verts, i, j):
    dz, dy, dx = verts[i] - verts[j]
    return math.sqrt(dz * dz + dy * dy + dx * dx)


def reference_pgd(verts, indptr, indices, radius, p0):
    """The paper's pseudo-code, line by line (§2.2.2), neighbours nearest first (ties by position)."""
    d = {p0: 0.0}
    sigma = [p0]
    in_sigma = {p0}
    q = deque([p0])
    while q:
        pi = q.popleft()
        di = d[pi]
        row = [int(j) for j in indices[indptr[pi] : indptr[pi + 1]]]
        row.sort(key=lambda j: (_edge(verts, pi, j), *verts[j]))
        for pj in row:
            if pj not in in_sigma:
                dz, dy, dx = verts[pi] - verts[pj]
                dj = di + math.sqrt(dz * dz + dy * dy + dx * dx)
                if dj < radius:
                    d[pj] = dj
                    in_sigma.add(pj)
                    sigma.append(pj)
                    q.append(pj)
    return np.array(sigma), np.array([d[v] for v in sigma])


def csr_from_edges(n, edges):
    m = sp.coo_matrix((np.ones(len(edges)), tuple(np.array(edges).T)), shape=(n, n))
    m = ((m + m.T) > 0).tocsr()
    m.sort_indices()
    return m.indptr.astype(np.int64), m.indices.astype(np.int64)


def grid_mesh(ny, nx):
    """Unit grid in the (y, x) plane, each square split along its (y, x)->(y+1, x+1) diagonal."""
    yy, xx = np.mgrid[0:ny, 0:nx]
    verts = np.stack([np.zeros(yy.size), yy.ravel(), xx.ravel()], axis=1).astype(float)
    faces = []
    for y in range(ny - 1):
        for x in range(nx - 1):
            a, b, c, d = y * nx + x, y * nx + x + 1, (y + 1) * nx + x, (y + 1) * nx + x + 1
            faces += [(a, b, d), (a, d, c)]
    return verts, np.array(faces)


# ----------------------------------------------------------------------------
# mesh_adjacency


def test_adjacency_two_triangles_by_hand():
    indptr, indices = mesh_adjacency(np.array([[0, 1, 2], [2, 1, 3]]), 5)
    assert indptr.dtype == np.int64 and indices.dtype == np.int64
    rows = [indices[indptr[v] : indptr[v + 1]].tolist() for v in range(5)]
    assert rows == [[1, 2], [0, 2, 3], [0, 1, 3], [1, 2], []]  # vertex 4 is in no face


def test_adjacency_drops_self_loops_and_duplicates():
    indptr, indices = mesh_adjacency([[0, 0, 1], [1, 0, 2], [0, 1, 2]], 3)
    rows = [indices[indptr[v] : indptr[v + 1]].tolist() for v in range(3)]
    assert rows == [[1, 2], [0, 2], [0, 1]]


def test_adjacency_matches_scipy_on_sphere(sphere):
    verts, faces, indptr, indices = sphere
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    ref_ptr, ref_idx = csr_from_edges(verts.shape[0], e)
    np.testing.assert_array_equal(indptr, ref_ptr)
    np.testing.assert_array_equal(indices, ref_idx)
    # closed triangle mesh: V − E + F = 2
    assert verts.shape[0] - indices.size // 2 + faces.shape[0] == 2


@pytest.mark.parametrize(
    "faces, n, match",
    [
        (np.zeros((3, 4), int), 5, "shape"),
        (np.array([[0, 1, 5]]), 5, "outside"),
        (np.array([[0, -1, 2]]), 5, "outside"),
        (np.array([[0.0, 1.0, 2.0]]), 5, "integer"),
        (np.array([[0, 1, 2]]), -1, "n_vertices"),
    ],
)
def test_adjacency_bad_input(faces, n, match):
    with pytest.raises(ValueError, match=match):
        mesh_adjacency(faces, n)


# ----------------------------------------------------------------------------
# PGD on hand-made meshes


def test_pgd_strip_by_hand():
    verts = np.array([[0.0, 0, x] for x in range(5)])
    indptr, indices = csr_from_edges(5, [(i, i + 1) for i in range(4)])
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 2.5, seeds=[0, 2])
    np.testing.assert_array_equal(nb.indptr, [0, 3, 8])
    np.testing.assert_array_equal(nb.indices, [0, 1, 2, 2, 1, 3, 0, 4])
    np.testing.assert_array_equal(nb.distance, [0, 1, 2, 0, 1, 1, 2, 2])
    # strict d_j < r: a vertex exactly at r is out
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 2.0, seeds=[0])
    np.testing.assert_array_equal(nb.indices, [0, 1])


def test_pgd_grid_by_hand():
    verts, faces = grid_mesh(3, 3)  # index 3*y + x; vertex 4 is the centre
    indptr, indices = mesh_adjacency(faces, 9)
    assert indices[indptr[4] : indptr[5]].tolist() == [0, 1, 3, 5, 7, 8]
    s2 = math.sqrt(2.0)
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 1.2, seeds=[4])
    assert nb.indices.tolist() == [4, 1, 3, 5, 7]  # the √2 diagonals are out
    np.testing.assert_array_equal(nb.distance, [0, 1, 1, 1, 1])
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 2.5, seeds=[4])
    # nearest first (ties by position, (z, y, x)): the four unit edges, the two diagonals,
    # then 2 (from 1) and 6 (from 3) at two edges
    assert nb.indices.tolist() == [4, 1, 3, 5, 7, 0, 8, 2, 6]
    np.testing.assert_array_equal(nb.distance, [0, 1, 1, 1, 1, s2, s2, 2, 2])


def test_pgd_fig2_style_path_lengths():
    # a 3-edge path 0-1-2-3 with bends: d(p0, p3) is the sum of the edge lengths
    verts = np.array([[0.0, 0, 0], [0, 0, 1], [0, 2, 1], [3, 2, 1]])
    indptr, indices = csr_from_edges(4, [(0, 1), (1, 2), (2, 3)])
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 10.0, seeds=[0])
    assert nb.indices.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(nb.distance, [0, 1, 3, 6], rtol=0, atol=1e-15)


def test_pgd_rejected_vertex_can_be_found_again():
    # triangles (0,1,2), (1,3,2); vertex 3 is far from 1 but one unit from 2
    verts = np.array([[0.0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 2, 0]])
    indptr, indices = mesh_adjacency([[0, 1, 2], [1, 3, 2]], 4)
    far = 1 + math.sqrt(5.0)
    # r = 2.5: from 1 (expanded first) d_3 = 1 + √5 is rejected; from 2 it is 2 and accepted
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 2.5, seeds=[0])
    assert nb.indices.tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(nb.distance, [0, 1, 1, 2])
    # r = 4: accepted at first discovery (from 1) and never updated: PGD > geodesic
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 4.0, seeds=[0])
    assert nb.indices.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(nb.distance, [0, 1, 1, far], rtol=1e-15)
    g = geodesic_neighbourhood(verts, indptr, indices, 4.0, seeds=[0])
    assert g.indices.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(g.distance, [0, 1, 1, 2], rtol=1e-15)


# ----------------------------------------------------------------------------
# PGD against the reference, on a marching-cubes sphere


@pytest.mark.parametrize("radius", [5.0, 3.0])
def test_pgd_equals_reference(sphere, radius):
    verts, _, indptr, indices = sphere
    seeds = np.random.default_rng(1).choice(verts.shape[0], 300, replace=False)
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, radius, seeds=seeds)
    np.testing.assert_array_equal(nb.seeds, seeds)
    for k, p0 in enumerate(seeds):
        idx, dist = nb.neighbours(k)
        ref_idx, ref_dist = reference_pgd(verts, indptr, indices, radius, int(p0))
        np.testing.assert_array_equal(idx, ref_idx)
        np.testing.assert_array_equal(dist, ref_dist)


def test_pgd_defaults_to_all_seeds_and_is_reproducible(sphere):
    verts, _, indptr, indices = sphere
    a = pseudo_geodesic_neighbourhood(verts, indptr, indices, 4.0)
    np.testing.assert_array_equal(a.seeds, np.arange(verts.shape[0]))
    assert len(a) == verts.shape[0]
    np.testing.assert_array_equal(a.indices[a.indptr[:-1]], a.seeds)  # seed first
    assert np.all(a.distance[a.indptr[:-1]] == 0)
    b = pseudo_geodesic_neighbourhood(verts, indptr, indices, 4.0, n_jobs=2)
    np.testing.assert_array_equal(a.indptr, b.indptr)
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_array_equal(a.distance, b.distance)
    # no duplicates within a neighbourhood
    for k in range(0, len(a), 97):
        idx, _ = a.neighbours(k)
        assert np.unique(idx).size == idx.size


@pytest.mark.parametrize(
    "fn", [pseudo_geodesic_neighbourhood, geodesic_neighbourhood, euclidean_ball_neighbourhood]
)
def test_buffer_growth_gives_same_result(sphere, fn):
    verts, _, indptr, indices = sphere
    seeds = np.arange(0, verts.shape[0], 7)
    kernel = {
        pseudo_geodesic_neighbourhood: nbm._pgd_kernel,
        geodesic_neighbourhood: nbm._dijkstra_kernel,
        euclidean_ball_neighbourhood: nbm._ball_kernel,
    }[fn]
    verts, indptr, indices, elen, _ = nbm._prepare(verts, indptr, indices)
    heap = 1 if kernel is nbm._dijkstra_kernel else 0
    # one entry per seed and a one-slot heap: every buffer grows, seeds restart
    ptr, idx, dist = nbm._search(
        kernel, verts, indptr, indices, elen, seeds, 5.0, np.iinfo(np.int64).max, 1, heap
    )
    nb = fn(verts, indptr, indices, 5.0, seeds=seeds)
    np.testing.assert_array_equal(ptr, nb.indptr)
    np.testing.assert_array_equal(idx, nb.indices)
    np.testing.assert_array_equal(dist, nb.distance)


@pytest.mark.parametrize(
    "fn", [pseudo_geodesic_neighbourhood, geodesic_neighbourhood, euclidean_ball_neighbourhood]
)
def test_max_size_is_truncation(sphere, fn):
    verts, _, indptr, indices = sphere
    seeds = np.arange(0, verts.shape[0], 5)
    full = fn(verts, indptr, indices, 5.0, seeds=seeds)
    for m in (1, 16, 40):
        cut = fn(verts, indptr, indices, 5.0, seeds=seeds, max_size=m)
        ref = truncate_neighbourhoods(full, m)
        np.testing.assert_array_equal(cut.indptr, ref.indptr)
        np.testing.assert_array_equal(cut.indices, ref.indices)
        np.testing.assert_array_equal(cut.distance, ref.distance)
        np.testing.assert_array_equal(neighbourhood_sizes(cut), np.minimum(full.sizes, m))


def test_truncate_by_hand():
    nb = Neighbourhoods(
        indptr=np.array([0, 3, 4, 8]),
        indices=np.arange(8),
        distance=np.arange(8.0),
        seeds=np.array([0, 3, 4]),
    )
    t = nb.truncate(2)
    np.testing.assert_array_equal(t.indptr, [0, 2, 3, 5])
    np.testing.assert_array_equal(t.indices, [0, 1, 3, 4, 5])
    np.testing.assert_array_equal(t.distance, [0, 1, 3, 4, 5])
    np.testing.assert_array_equal(neighbourhood_sizes(nb), [3, 1, 4])


def test_relabelled_submesh_gives_same_neighbourhoods(sphere):
    """A chunk with a halo, relabelled order-preservingly, as the workflow ships it."""
    verts, faces, indptr, indices = sphere
    r = 5.0
    rows = np.repeat(np.arange(verts.shape[0]), np.diff(indptr))
    max_edge = np.linalg.norm(verts[rows] - verts[indices], axis=1).max()
    z = verts[:, 0]
    z0, z1 = np.quantile(z, [0.4, 0.6])
    core = np.flatnonzero((z >= z0) & (z < z1))
    keep = (z >= z0 - r - 2 * max_edge) & (z < z1 + r + 2 * max_edge)
    sub_faces_mask = keep[faces].all(axis=1)
    glob = np.flatnonzero(keep)  # sub index -> global index, increasing
    sub_faces = np.searchsorted(glob, faces[sub_faces_mask])
    sub_ptr, sub_idx = mesh_adjacency(sub_faces, glob.size)
    sub_seeds = np.searchsorted(glob, core)
    for fn in (pseudo_geodesic_neighbourhood, geodesic_neighbourhood, euclidean_ball_neighbourhood):
        whole = fn(verts, indptr, indices, r, seeds=core)
        part = fn(verts[glob], sub_ptr, sub_idx, r, seeds=sub_seeds)
        np.testing.assert_array_equal(part.indptr, whole.indptr)
        np.testing.assert_array_equal(glob[part.indices], whole.indices)
        np.testing.assert_array_equal(part.distance, whole.distance)
    # the order of the labels does not matter either: reversed labels, same neighbourhoods
    rev = glob[::-1]
    rev_ptr, rev_idx = mesh_adjacency(glob.size - 1 - sub_faces, glob.size)
    for fn in (pseudo_geodesic_neighbourhood, geodesic_neighbourhood, euclidean_ball_neighbourhood):
        part = fn(verts[rev], rev_ptr, rev_idx, r, seeds=glob.size - 1 - sub_seeds)
        whole = fn(verts, indptr, indices, r, seeds=core)
        np.testing.assert_array_equal(part.indptr, whole.indptr)
        np.testing.assert_array_equal(rev[part.indices], whole.indices)
        np.testing.assert_array_equal(part.distance, whole.distance)


@pytest.mark.parametrize(
    "fn", [pseudo_geodesic_neighbourhood, geodesic_neighbourhood, euclidean_ball_neighbourhood]
)
def test_neighbourhoods_do_not_depend_on_vertex_numbering(sphere, fn):
    """A random relabelling, shuffled faces with rotated corners, shuffled CSR rows: same result."""
    verts, faces, indptr, indices = sphere
    rng = np.random.default_rng(7)
    perm = rng.permutation(verts.shape[0])  # new vertex i is old vertex perm[i]
    inv = np.argsort(perm)
    f2 = np.roll(inv[faces][rng.permutation(len(faces))], 1, axis=1)
    p2, i2 = mesh_adjacency(f2, verts.shape[0])
    for v in range(verts.shape[0]):  # rows in any order are accepted
        i2[p2[v] : p2[v + 1]] = rng.permutation(i2[p2[v] : p2[v + 1]])
    seeds = rng.choice(verts.shape[0], 400, replace=False)
    a = fn(verts, indptr, indices, 5.0, seeds=seeds)
    b = fn(verts[perm], p2, i2, 5.0, seeds=inv[seeds])
    np.testing.assert_array_equal(a.indptr, b.indptr)
    np.testing.assert_array_equal(a.indices, perm[b.indices])
    np.testing.assert_array_equal(a.distance, b.distance)


# ----------------------------------------------------------------------------
# geodesic and ball variants; relations between the three


def test_geodesic_equals_scipy_dijkstra(sphere):
    verts, _, indptr, indices = sphere
    r = 5.0
    seeds = np.random.default_rng(2).choice(verts.shape[0], 200, replace=False)
    ref = dijkstra(edge_weight_matrix(verts, indptr, indices), indices=seeds, limit=r)
    nb = geodesic_neighbourhood(verts, indptr, indices, r, seeds=seeds)
    for k in range(seeds.size):
        idx, dist = nb.neighbours(k)
        ref_idx = np.flatnonzero(ref[k] < r)
        np.testing.assert_array_equal(np.sort(idx), ref_idx)
        np.testing.assert_allclose(dist, ref[k, idx], rtol=1e-13, atol=0)
        assert idx[0] == seeds[k] and np.all(np.diff(dist) >= 0)


def test_pgd_bounds(sphere):
    """PGD ≥ geodesic ≥ Euclidean; PGD's Σ is inside the geodesic neighbourhood."""
    verts, _, indptr, indices = sphere
    r = 5.0
    seeds = np.arange(0, verts.shape[0], 11)
    ref = dijkstra(edge_weight_matrix(verts, indptr, indices), indices=seeds, limit=r)
    pgd = pseudo_geodesic_neighbourhood(verts, indptr, indices, r, seeds=seeds)
    n_longer = 0
    for k, p0 in enumerate(seeds):
        idx, dist = pgd.neighbours(k)
        geo = ref[k, idx]
        assert np.all(geo <= dist + 1e-12)
        n_longer += int(np.sum(dist > geo + 1e-9))
        euclid = np.linalg.norm(verts[idx] - verts[p0], axis=1)
        assert np.all(euclid <= dist + 1e-12) and np.all(euclid < r)
    assert n_longer > 0  # the "pseudo": some first-found paths are not shortest
    # as sets: PGD ⊆ geodesic ⊆ ball
    geo = geodesic_neighbourhood(verts, indptr, indices, r, seeds=seeds)
    ball = euclidean_ball_neighbourhood(verts, indptr, indices, r, seeds=seeds)
    n_strict = 0
    for k in range(seeds.size):
        p, g, b = (set(nb.neighbours(k)[0].tolist()) for nb in (pgd, geo, ball))
        assert p <= g <= b
        n_strict += len(g) > len(p)
    assert n_strict > 0


def test_ball_is_connected_part_of_ball(sphere):
    verts, _, indptr, indices = sphere
    r = 4.0
    seeds = np.arange(0, verts.shape[0], 37)
    nb = euclidean_ball_neighbourhood(verts, indptr, indices, r, seeds=seeds)
    graph = sp.csr_matrix((np.ones(indices.size), indices, indptr), shape=(verts.shape[0],) * 2)
    for k, p0 in enumerate(seeds):
        idx, dist = nb.neighbours(k)
        euclid = np.linalg.norm(verts - verts[p0], axis=1)
        inside = np.flatnonzero(euclid <= r)
        _, lab = connected_components(graph[inside][:, inside], directed=False)
        ref = inside[lab == lab[np.searchsorted(inside, p0)]]
        assert idx[0] == p0
        np.testing.assert_array_equal(np.sort(idx), ref)
        np.testing.assert_allclose(dist, euclid[idx], rtol=1e-15)


def test_no_method_crosses_a_thin_fold():
    """Two 4 x 4 mm sheets 1 mm apart joined along x = 4 (a fold): from x = 0 on one
    sheet the other sheet is 1 mm away in 3-D but 9 mm along the surface."""
    va, fa = grid_mesh(5, 5)
    vb = va.copy()
    vb[:, 0] = 1.0
    verts = np.concatenate([va, vb])
    hinge = [(5 * y + 4, 5 * (y + 1) + 4, 25 + 5 * (y + 1) + 4) for y in range(4)]
    hinge += [(5 * y + 4, 25 + 5 * (y + 1) + 4, 25 + 5 * y + 4) for y in range(4)]
    faces = np.concatenate([fa, fa + 25, hinge])
    indptr, indices = mesh_adjacency(faces, 50)
    near = np.linalg.norm(verts[25:] - verts[10], axis=1) < 3.0
    assert near.sum() > 5  # plenty of the far sheet is inside a 3-D ball of radius 3
    for fn in (pseudo_geodesic_neighbourhood, geodesic_neighbourhood, euclidean_ball_neighbourhood):
        nb = fn(verts, indptr, indices, 3.0, seeds=[10])  # (y, x) = (2, 0) on sheet 0
        assert nb.indices.max() < 25 and nb.sizes[0] >= 9
        nb = fn(verts, indptr, indices, 7.0, seeds=[10])
        assert nb.indices.max() >= 25  # reached through the fold (path 4 + 1 + ...)
    # a vertex on the fold line is 1 mm from its partner and is reached by all
    nb = geodesic_neighbourhood(verts, indptr, indices, 1.5, seeds=[14])
    assert 39 in nb.indices.tolist()


# ----------------------------------------------------------------------------
# helpers, batches and bad input


def test_seed_batches_and_iter_neighbourhoods(sphere):
    verts, _, indptr, indices = sphere
    batches = list(seed_batches(10, 4))
    assert [b.tolist() for b in batches] == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    seeds = np.arange(3, verts.shape[0], 3)
    whole = pseudo_geodesic_neighbourhood(verts, indptr, indices, 5.0, seeds=seeds)
    parts = list(iter_neighbourhoods(verts, indptr, indices, 5.0, seeds=seeds, batch_size=500))
    assert len(parts) == math.ceil(seeds.size / 500)
    np.testing.assert_array_equal(np.concatenate([p.seeds for p in parts]), seeds)
    np.testing.assert_array_equal(np.concatenate([p.indices for p in parts]), whole.indices)
    np.testing.assert_array_equal(np.concatenate([p.distance for p in parts]), whole.distance)
    np.testing.assert_array_equal(np.concatenate([p.sizes for p in parts]), whole.sizes)
    g = next(iter_neighbourhoods(verts, indptr, indices, 5.0, seeds=seeds, method="geodesic"))
    ref = geodesic_neighbourhood(verts, indptr, indices, 5.0, seeds=seeds)
    np.testing.assert_array_equal(g.indices, ref.indices)


def test_empty_and_repeated_seeds(sphere):
    verts, _, indptr, indices = sphere
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 5.0, seeds=np.array([], int))
    assert len(nb) == 0 and nb.indptr.tolist() == [0] and nb.indices.size == 0
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 5.0, seeds=[7, 7])
    a, b = nb.neighbours(0)[0], nb.neighbours(1)[0]
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(radius_mm=0.0), "radius_mm"),
        (dict(radius_mm=float("nan")), "radius_mm"),
        (dict(radius_mm=3.0, seeds=[0, 99]), "seeds"),
        (dict(radius_mm=3.0, seeds=[[0]]), "seeds"),
        (dict(radius_mm=3.0, seeds=[0.5]), "seeds"),
        (dict(radius_mm=3.0, max_size=0), "max_size"),
        (dict(radius_mm=3.0, n_jobs=0), "n_jobs"),
    ],
)
def test_bad_search_input(kwargs, match):
    verts, faces = grid_mesh(3, 3)
    indptr, indices = mesh_adjacency(faces, 9)
    with pytest.raises(ValueError, match=match):
        pseudo_geodesic_neighbourhood(verts, indptr, indices, **kwargs)


def test_bad_graph_input():
    verts, faces = grid_mesh(3, 3)
    indptr, indices = mesh_adjacency(faces, 9)
    with pytest.raises(ValueError, match="verts"):
        geodesic_neighbourhood(verts[:, :2], indptr, indices, 3.0)
    with pytest.raises(ValueError, match="indptr"):
        geodesic_neighbourhood(verts, indptr[:-1], indices, 3.0)
    with pytest.raises(ValueError, match="indices"):
        euclidean_ball_neighbourhood(verts, indptr, indices + 9, 3.0)
    dup = indices.copy()
    dup[1] = dup[0]
    with pytest.raises(ValueError, match="twice"):
        pseudo_geodesic_neighbourhood(verts, indptr, dup, 3.0)
    bad = indptr.copy()
    bad[3] = bad[5]
    with pytest.raises(ValueError, match="non-decreasing"):
        pseudo_geodesic_neighbourhood(verts, bad, indices, 3.0)
    with pytest.raises(ValueError, match="method"):
        next(iter_neighbourhoods(verts, indptr, indices, 3.0, method="bfs"))
    with pytest.raises(ValueError, match="batch_size"):
        next(seed_batches(10, 0))
