"""The project's own estimator (tasks/adaptive.py) against analytic truth.

Lumen convention throughout: curvature > 0 where the surface bends toward its normal. A ball
with outward normals (a polyp seen from the air) has H = -1/R; a tube seen from inside H = +1/(2R).
"""

import numpy as np
import pytest
from skimage.measure import marching_cubes

from ctc_cad.tasks.adaptive import adaptive_curvature, normal_fit_curvature, oriented_mesh_normals, reach_mm
from ctc_cad.tasks.neighbourhood import mesh_adjacency, pseudo_geodesic_neighbourhood
from ctc_cad.tasks.surface import mesh_vertex_normals

H_VOX = 0.7
C = np.array([0.13, -0.21, 0.07])


def _mesh(field, lo, hi, level=0.0):
    g = [np.arange(a, b + 1e-9, H_VOX) for a, b in zip(lo, hi, strict=True)]
    Z, Y, X = np.meshgrid(*g, indexing="ij")
    v, f, _, _ = marching_cubes(field(Z, Y, X), level, spacing=(H_VOX,) * 3)
    return v.astype(np.float64) + np.array([a[0] for a in g]), f.astype(np.int64)


@pytest.fixture(scope="module")
def ball():
    R = 6.0
    v, f = _mesh(
        lambda Z, Y, X: np.sqrt((Z - C[0]) ** 2 + (Y - C[1]) ** 2 + (X - C[2]) ** 2) - R, [-9] * 3, [9] * 3
    )
    n = (v - C) / np.linalg.norm(v - C, axis=1, keepdims=True)  # out of the ball, into the air
    return R, v, f, n


@pytest.fixture(scope="module")
def torus():
    """Air torus seen from inside: ring radius 12 mm in the (y, x) plane, tube radius 4 mm."""
    Rr, r = 12.0, 4.0

    def sd(Z, Y, X):
        rho = np.sqrt((Y - C[1]) ** 2 + (X - C[2]) ** 2)
        return np.sqrt((rho - Rr) ** 2 + (Z - C[0]) ** 2) - r

    v, f = _mesh(sd, [-6, -18, -18], [6, 18, 18])
    q = v - C
    rho = np.sqrt(q[:, 1] ** 2 + q[:, 2] ** 2)
    core = np.stack([np.zeros(len(v)), q[:, 1] * Rr / rho, q[:, 2] * Rr / rho], axis=1)
    n = core - q  # toward the tube's core circle: into the air (lumen)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    cosv = (rho - Rr) / np.linalg.norm(q - core, axis=1)
    k_tube, k_ring = 1.0 / r, cosv / (Rr + r * cosv)
    return v, f, n, 0.5 * (k_tube + k_ring), k_tube * k_ring


def _adaptive(v, f, n, **kw):
    ip, ix = mesh_adjacency(f, len(v))
    return adaptive_curvature(v, n, ip, ix, **kw)


def test_normal_fit_is_unbiased_on_a_sphere_at_any_radius(ball):
    # n(p) = (p - c)/R is linear in p: the fit has no (r/R)^2 bias, unlike a height fit
    R, v, f, n = ball
    ip, ix = mesh_adjacency(f, len(v))
    seeds = np.arange(0, len(v), 7)
    nb = pseudo_geodesic_neighbourhood(v, ip, ix, 8.0, seeds=seeds)
    for r in (1.5, 3.0, 6.0, 8.0):
        out = normal_fit_curvature(v, n, nb, radius_mm=r)
        assert np.max(np.abs(out["H"] * R + 1.0)) < 0.01, r  # vertex radii are within 0.3 %
        assert np.max(np.abs(out["K"] * R * R - 1.0)) < 0.02, r
        assert np.all(out["k1"] >= out["k2"])


def test_gaussian_weights_within_one_ulp_of_exp():
    """The fits' weights: the vector polynomial on [-1, 0] is within 1 ulp of the C library's
    exp (and exactly 1 at 0); the ``wide`` path (arguments below -1) is exp itself."""
    from ctc_cad.tasks.adaptive import _gaussian_weights

    x = np.concatenate([np.linspace(-1.0, 0.0, 200_001), -np.random.default_rng(1).random(200_000)])
    w = x.copy()
    _gaussian_weights(w, len(w), False)
    ref = np.exp(x)
    assert np.max(np.abs(w - ref) / np.spacing(ref)) <= 1.0
    assert w[200_000] == 1.0 and np.mean(w == ref) > 0.5
    wide = -3.0 * np.random.default_rng(2).random(1000)
    w = wide.copy()
    _gaussian_weights(w, 600, True)  # only the first n change
    assert np.array_equal(w[:600], np.exp(wide[:600])) and np.array_equal(w[600:], wide[600:])


def _normal_fit_reference(v, n, nb, i, r, sigma_frac):
    """Seed i's fit by its definition: weighted least squares of the normal model on the
    samples closer than r (pseudo-geodesic) whose normal is within 90 degrees of the seed's."""
    from ctc_cad.tasks.patch import local_frames

    row = slice(nb.indptr[i], nb.indptr[i + 1])
    q, d = nb.indices[row], nb.distance[row]
    s = nb.seeds[i]
    e1, e2 = (e[0] for e in local_frames(n[s][None]))
    keep = (d < r) & (n[q] @ n[s] > 0)
    q, d = q[keep], d[keep]
    u, t = (v[q] - v[s]) @ e1, (v[q] - v[s]) @ e2
    sw = np.sqrt(np.exp(-(d**2) / (2 * (sigma_frac * r) ** 2)))
    one, zero = np.ones(len(q)), np.zeros(len(q))
    # unknowns (alpha0, beta0, a, b, c): alpha = alpha0 - a u - b t, beta = beta0 - b u - c t
    A = np.concatenate([np.stack([one, zero, -u, -t, zero], 1), np.stack([zero, one, zero, -u, -t], 1)])
    y = np.concatenate([n[q] @ e1, n[q] @ e2])
    w = np.concatenate([sw, sw])
    return np.linalg.lstsq(A * w[:, None], y * w, rcond=None)[0][2:]


@pytest.mark.parametrize("sigma_frac", [0.75, 0.35])  # 0.35: weights down to e^-4, the C library's exp
def test_normal_fit_is_the_weighted_least_squares_fit(torus, sigma_frac):
    v, f, n, _, _ = torus
    ip, ix = mesh_adjacency(f, len(v))
    seeds = np.random.default_rng(4).choice(len(v), 40, replace=False)
    nb = pseudo_geodesic_neighbourhood(v, ip, ix, 4.0, seeds=seeds)
    out = normal_fit_curvature(v, n, nb, radius_mm=3.0, sigma_frac=sigma_frac)
    ref = np.array([_normal_fit_reference(v, n, nb, i, 3.0, sigma_frac) for i in range(len(seeds))])
    np.testing.assert_allclose(out["H"], 0.5 * (ref[:, 0] + ref[:, 2]), rtol=0, atol=1e-10)
    np.testing.assert_allclose(out["K"], ref[:, 0] * ref[:, 2] - ref[:, 1] ** 2, rtol=0, atol=1e-10)
    assert np.ptp(out["H"]) > 0.02  # H varies on a torus


def test_adaptive_on_a_sphere(ball):
    R, v, f, n = ball
    for faces in (None, f):  # exact normals, then the mesh's own normals on large patches
        out = _adaptive(v, f, n, faces=faces)
        assert np.all(np.isfinite(out["H"]))
        assert abs(np.median(out["H"]) * R + 1.0) < 0.01
        assert np.percentile(np.abs(out["H"] * R + 1.0), 95) < (0.01 if faces is None else 0.03)
        # the radius follows the curvature: about 0.8 R
        assert np.all(np.abs(out["radius"] - 0.8 * R) < 0.1 * R)


def test_adaptive_on_a_torus_from_inside(torus):
    v, f, n, H, K = torus
    out = _adaptive(v, f, n, faces=f)
    rel = np.abs(out["H"] - H) / np.abs(H)
    assert np.median(rel) < 0.03
    assert np.median(np.abs(out["K"] - K)) < 0.01 * np.max(np.abs(K)) * 5
    # the inner equator is a saddle (K < 0), the outer one elliptic
    assert np.mean(np.sign(out["K"]) == np.sign(K)) > 0.95


def test_adaptive_on_a_quadric_saddle():
    """Height field z = (x^2 - y^2) / (2a) as a triangulated grid, exact normals: at the
    origin k1 = 1/a, k2 = -1/a, H = 0, K = -1/a^2."""
    a = 10.0
    g = np.arange(-12.0, 12.01, 0.6)
    Yg, Xg = np.meshgrid(g, g, indexing="ij")
    Zg = (Xg**2 - Yg**2) / (2 * a)
    v = np.stack([Zg.ravel(), Yg.ravel(), Xg.ravel()], axis=1)
    m = len(g)
    idx = np.arange(m * m).reshape(m, m)
    f = np.concatenate(
        [
            np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()], 1),
            np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1),
        ]
    )
    # normal (1, -f_y, -f_x) in (z, y, x): bending toward +z is positive curvature
    n = np.stack([np.ones(len(v)), Yg.ravel() / a, -Xg.ravel() / a], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    centre = np.flatnonzero((np.abs(v[:, 1]) < 1.0) & (np.abs(v[:, 2]) < 1.0))
    W = 1 + (v[centre, 1] ** 2 + v[centre, 2] ** 2) / a**2
    K_true = -1.0 / (a * a * W * W)
    ip, ix = mesh_adjacency(f, len(v))
    nb = pseudo_geodesic_neighbourhood(v, ip, ix, 3.0, seeds=centre)
    small = normal_fit_curvature(v, n, nb, radius_mm=3.0)
    np.testing.assert_allclose(small["K"], K_true, rtol=0.05)
    np.testing.assert_allclose(small["k1"], 1.0 / a, rtol=0.03)
    np.testing.assert_allclose(small["k2"], -1.0 / a, rtol=0.03)
    # adaptive picks r = 0.8/|k| = 8 mm, where this saddle's curvature has halved (it varies
    # on the scale 1/|k|, unlike a sphere's, cylinder's or the colon's tori): each principal
    # curvature reads 14 % low (docs/curvature.md); H = 0 by symmetry
    out = _adaptive(v, f, n, seeds=centre)
    assert np.all(out["K"] < 0) and np.max(np.abs(out["H"])) < 0.002
    np.testing.assert_allclose(out["k1"], 1.0 / a, rtol=0.2)
    np.testing.assert_allclose(out["k2"], -1.0 / a, rtol=0.2)


def test_adaptive_radius_and_coarse_cells():
    # a nearly flat surface (R = 60 mm) is fitted at r_max on the coarse cells; K, H still right
    R = 60.0
    v, f = _mesh(
        lambda Z, Y, X: np.sqrt((Z - C[0] - R) ** 2 + (Y - C[1]) ** 2 + (X - C[2]) ** 2) - R,
        [-2, -14, -14],
        [3, 14, 14],
    )
    n = (v - (C + [R, 0, 0])) / np.linalg.norm(v - (C + [R, 0, 0]), axis=1, keepdims=True)
    keep = np.flatnonzero(np.hypot(v[:, 1], v[:, 2]) < 2.0)
    out = _adaptive(v, f, n, seeds=keep)
    assert np.all(out["radius"] == 10.0)
    np.testing.assert_allclose(out["H"], -1.0 / R, rtol=0.05)


def _coarse_reference(v, ct_n, mesh_n, seed, r, cells, h, r_max, sigma_frac):
    """The coarse fit by its definition: a least-squares fit of the normal model on the
    vertices of the reachable cells (centroid closer than r, CT normal within 90 degrees of
    the seed's), every vertex weighted by its cell centroid's Gaussian weight."""
    from ctc_cad.tasks.patch import local_frames

    cell, cp, agg, cg, cptr, cidx = cells
    nb = pseudo_geodesic_neighbourhood(cp, cptr, cidx, r_max + np.sqrt(3.0) * h, seeds=[cell[seed]])
    n0 = ct_n[seed] / np.linalg.norm(ct_n[seed])
    e1, e2 = (e[0] for e in local_frames(n0[None]))
    rows, sw = [], []
    for q in nb.indices:
        d2 = np.sum((cp[q] - v[seed]) ** 2)
        if d2 >= r * r or agg[q, 0] <= 0 or cg[q] @ n0 <= 0:
            continue
        w = np.exp(-d2 / (2 * (sigma_frac * r) ** 2))
        for i in np.flatnonzero(cell == q):
            u, t = (v[i] - v[seed]) @ e1, (v[i] - v[seed]) @ e2
            al, be = mesh_n[i] @ e1, mesh_n[i] @ e2
            # unknowns (alpha0, beta0, a, b, c): alpha = alpha0 - a u - b t, beta = beta0 - b u - c t
            rows += [([1, 0, -u, -t, 0], al), ([0, 1, 0, -u, -t], be)]
            sw += [np.sqrt(w)] * 2
    A = np.array([r_[0] for r_ in rows]) * np.array(sw)[:, None]
    y = np.array([r_[1] for r_ in rows]) * np.array(sw)
    return np.linalg.lstsq(A, y, rcond=None)[0][2:]


@pytest.mark.parametrize("sf", [0.75, 0.35])  # 0.35: weights down to e^-4, the C library's exp
def test_coarse_fit_is_the_fit_on_the_vertices_of_its_cells(torus, sf):
    """The grouped cell-sum fit (one matrix product per cell's seeds, sums shifted to each
    seed) equals the weighted least-squares fit on the vertices themselves."""
    from ctc_cad.tasks.adaptive import _coarse_cells, _coarse_fit

    v, f, n, _, _ = torus
    ip, ix = mesh_adjacency(f, len(v))
    mesh_n = oriented_mesh_normals(v, f, n)
    h, r_max = 1.9, 10.0
    cells = _coarse_cells(v, ip, ix, mesh_n, n, h)
    rng = np.random.default_rng(3)
    # every vertex of 10 cells (groups of seeds sharing one product) and 30 others
    ten = rng.choice(np.unique(cells[0]), 10, replace=False)
    seeds = np.concatenate([np.flatnonzero(np.isin(cells[0], ten)), rng.choice(len(v), 30, replace=False)])
    radius = rng.uniform(5.5, r_max, len(seeds))
    radius[:3] = 1.0  # patches too small for 4 cells: no fit
    Sop, ns = np.full((len(seeds), 3), np.nan), np.zeros(len(seeds), np.int64)
    _coarse_fit(v, n, seeds, np.arange(len(seeds)), radius, r_max, h, sf, Sop, ns, cells)
    small = ns < 4
    assert small[:3].all() and np.isnan(Sop[small]).all() and not small[3:].any()
    ref = [
        _coarse_reference(v, n, mesh_n, s, rr, cells, h, r_max, sf)
        for s, rr in zip(seeds, radius, strict=True)
    ]
    np.testing.assert_allclose(Sop[3:], np.array(ref[3:]), rtol=0, atol=1e-10)
    assert len(seeds) > 60 and np.ptp(Sop[3:, 0] + Sop[3:, 2]) > 0.02  # H varies on a torus


def test_oriented_mesh_normals_match_surface(ball):
    _, v, f, n = ball
    mn = oriented_mesh_normals(v, f, n)
    ref = mesh_vertex_normals(v, f)
    ref[np.sum(ref * n, axis=1) < 0] *= -1
    np.testing.assert_allclose(mn, ref, atol=1e-12)
    assert np.all(np.sum(mn * n, axis=1) > 0.95)


def _coarse_cells_reference(v, ip, ix, mesh_n, ct_n, h):
    # the formula as numpy writes it: np.bincount sums vertex by vertex in index order, and
    # the cell graph from the set of (cell, cell) pairs of the mesh's edges
    key3 = np.floor(v / h).astype(np.int64)
    key3 -= key3.min(axis=0)
    span = key3.max(axis=0) + 1
    _, cell = np.unique((key3[:, 0] * span[1] + key3[:, 1]) * span[2] + key3[:, 2], return_inverse=True)
    C = int(cell.max()) + 1
    cnt = np.bincount(cell, minlength=C).astype(np.float64)
    cc = np.stack([np.bincount(cell, v[:, k], C) for k in range(3)], axis=1) / cnt[:, None]
    rel = v - cc[cell]
    sn = np.stack([np.bincount(cell, mesh_n[:, k], C) for k in range(3)], axis=1)
    sg = np.stack([np.bincount(cell, ct_n[:, k], C) for k in range(3)], axis=1)
    pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    Q = [np.bincount(cell, rel[:, a] * rel[:, b], C) for a, b in pairs]
    R = [np.bincount(cell, rel[:, a] * mesh_n[:, b], C) for a in range(3) for b in range(3)]
    ok = (np.linalg.norm(sn, axis=1) > 0.5 * cnt) & (np.linalg.norm(sg, axis=1) > 0.5 * cnt)
    agg = np.column_stack([np.where(ok, cnt, 0.0), sn, *Q, *R])
    cg = sg / np.maximum(np.linalg.norm(sg, axis=1), 1e-300)[:, None]
    src = np.repeat(np.arange(len(v)), np.diff(ip))
    cross = np.unique(np.stack([cell[src], cell[ix]], axis=1), axis=0)
    cross = cross[cross[:, 0] != cross[:, 1]]  # sorted by row, then by neighbour
    cptr = np.searchsorted(cross[:, 0], np.arange(C + 1))
    return cell, cc, agg, cg, cptr, cross[:, 1]


@pytest.mark.parametrize("numbering", ["marching cubes", "shuffled"])
def test_coarse_cells_bitwise_the_bincount_formula(torus, numbering):
    """The compiled cell sums and cell graph equal the numpy formula bit for bit, whatever
    the numbering (the sums' order follows it in both)."""
    from ctc_cad.tasks.adaptive import _coarse_cells

    v, f, n, _, _ = torus
    if numbering == "shuffled":
        perm = np.random.default_rng(5).permutation(len(v))
        inv = np.argsort(perm)
        v, n, f = v[perm], n[perm], inv[f]
    ip, ix = mesh_adjacency(f, len(v))
    mesh_n = oriented_mesh_normals(v, f, n)
    got = _coarse_cells(v, ip, ix, mesh_n, n, 1.9)
    ref = _coarse_cells_reference(v, ip, ix, mesh_n, n, 1.9)
    for name, a, b in zip(
        ("cell", "centroid", "aggregates", "ct normal", "indptr", "indices"), got, ref, strict=True
    ):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        assert np.array_equal(*(np.ascontiguousarray(x).view(np.uint8) for x in (a, b))), name
    assert len(got[4]) - 1 > 500 and (got[2][:, 0] > 0).mean() > 0.9  # many cells, nearly all kept


def test_oriented_mesh_normals_bitwise_the_numpy_formula(ball):
    """Area-weighted face normals summed face by face (np.add.at's order), divided by numpy's
    norm and turned toward the given normals, bit for bit: with a vertex no face uses, a
    degenerate face and given normals that point the other way on half the mesh."""
    _, v, f, n = ball
    V = len(v)
    v = np.vstack([v, [[30.0, 30.0, 30.0]]])  # a vertex without a face keeps its given normal
    f = np.vstack([f, [[0, 0, 1]]])  # a degenerate face adds nothing
    n = np.vstack([n, [[0.0, 0.6, 0.8]]])
    n[: len(n) // 2] *= -1.0
    # a flat triangle (face normal along z) whose given normals are exactly orthogonal to it
    # (a dot of 0: not flipped) or NaN (a NaN dot: not flipped either)
    v = np.vstack([v, [[40.0, 0.0, 0.0], [40.0, 1.0, 0.0], [40.0, 0.0, 1.0]]])
    f = np.vstack([f, [[V + 1, V + 2, V + 3]]])
    n = np.vstack([n, [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [np.nan, 0.0, 0.0]]])
    u, w = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    ref = np.zeros_like(v)
    np.add.at(ref, f.ravel(), np.repeat(np.cross(u, w), 3, axis=0))
    norm = np.linalg.norm(ref, axis=1)
    ok = norm > 0
    ref[ok] /= norm[ok, None]
    ref[~ok] = n[~ok]
    ref[np.sum(ref * n, axis=1) < 0] *= -1.0
    got = oriented_mesh_normals(v, f, n)
    assert np.array_equal(got.view(np.uint8), ref.view(np.uint8))
    assert np.array_equal(got[V], n[V]) and (np.sum(got[:V] * n[:V], axis=1) > 0.9).all()
    assert np.abs(got[-3:, 0]).tolist() == [1.0, 1.0, 1.0] and got[-3, 0] == got[-1, 0]
    with pytest.raises(ValueError, match="normals shape"):
        oriented_mesh_normals(v, f, n[:10])


def test_reach_and_bad_input(ball):
    _, v, f, n = ball
    assert reach_mm(10.0, 1.9) == pytest.approx(10.0 + 3 * np.sqrt(3) * 1.9)
    ip, ix = mesh_adjacency(f, len(v))
    with pytest.raises(ValueError, match="radii"):
        adaptive_curvature(v, n, ip, ix, r_min=5.0, r0=3.0)
    with pytest.raises(ValueError, match="c, cell_mm"):
        adaptive_curvature(v, n, ip, ix, c=0.0)
    with pytest.raises(ValueError, match="normals"):
        adaptive_curvature(v, n[:-1], ip, ix)
    with pytest.raises(ValueError, match="thin"):
        adaptive_curvature(v, n, ip, ix, thin=(0.0, 1.0))


def test_adaptive_on_a_cylinder_from_inside():
    """Air cylinder R = 7 mm along y seen from inside: k1 = 1/R, k2 = 0, H = 1/(2R), K = 0."""
    R = 7.0
    v, f = _mesh(lambda Z, Y, X: np.hypot(Z - C[0], X - C[2]) - R, [-9, -15, -9], [9, 15, 9])
    q = v - C
    n = -np.stack([q[:, 0], np.zeros(len(v)), q[:, 2]], axis=1)  # toward the axis: the lumen
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    body = np.flatnonzero(np.abs(q[:, 1]) < 2.0)  # far from the open ends
    out = _adaptive(v, f, n, faces=f, seeds=body)
    assert np.median(np.abs(out["H"] * 2 * R - 1.0)) < 0.01
    assert np.percentile(np.abs(out["H"] * 2 * R - 1.0), 95) < 0.03
    assert np.median(np.abs(out["K"])) < 0.02 / R**2
    np.testing.assert_allclose(np.median(out["k1"]), 1.0 / R, rtol=0.02)
    assert np.median(np.abs(out["k2"])) < 0.02 / R
