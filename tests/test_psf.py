"""The PSF correction of the adaptive estimator (tasks/psf.py, ``adaptive-psf``).

Lumen convention: a tissue ball seen from the air (a polyp) has k = -1/R, an air cylinder seen
from inside (the lumen) k1 = +1/R. A Gaussian blur of sigma shrinks both level sets (toward
their centres of curvature), so the mesh reads both too curved; the correction must bring both
back, i.e. make |k| smaller on the convex and on the concave side alike.
"""

import csv
import json

import numpy as np
import pytest
from bench_modules import load_benchmark
from chunk_helpers import chunk_parts, chunked_estimate
from scipy import optimize, stats
from skimage.measure import marching_cubes

from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.adaptive import adaptive_curvature
from ctc_cad.tasks.methods import parse_estimator, parse_methods
from ctc_cad.tasks.neighbourhood import mesh_adjacency, pseudo_geodesic_neighbourhood
from ctc_cad.tasks.pipeline import blur_terms, estimate, prepare_surface, with_sigma
from ctc_cad.tasks.psf import (
    PROFILE_BIN_MM,
    PROFILE_WINDOW_MM,
    add_profiles,
    apply_blur,
    blur_weight,
    edge_profile,
    hessian_of_field,
    profile_picks,
    profile_vertices,
    psf_sigma,
    undo_blur,
)
from ctc_cad.tasks.surface import mesh_vertex_normals
from ctc_cad.tasks.types import SurfaceMesh
from ctc_cad.workflows.dataset import dataset_graph

pa = load_benchmark("phantom_accuracy")


def _level_radius(R, sigma, dim):
    """Radius of the 0.5 level set of a Gaussian-blurred ball (dim 3) or disc (dim 2) of radius
    R: the blurred indicator at distance rho is the noncentral chi-square CDF (exact)."""
    f = lambda rho: stats.ncx2.cdf(R**2 / sigma**2, dim, rho**2 / sigma**2) - 0.5  # noqa: E731
    return optimize.brentq(f, 0.3 * R, R)


def _rotated(k1, k2, angle):
    """(a, b, c) of diag(k1, k2) in a tangent frame rotated by ``angle``."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])
    S = R @ np.diag([k1, k2]) @ R.T
    return np.array([[S[0, 0], S[0, 1], S[1, 1]]])


def _eig(Sop):
    a, b, c = Sop[0]
    return np.sort(np.linalg.eigvalsh(np.array([[a, b], [b, c]])))[::-1]


@pytest.mark.parametrize("R", [2.5, 5.0])
@pytest.mark.parametrize("sigma", [0.6, 0.7, 1.0])
def test_undo_blur_on_the_exact_level_sets(R, sigma):
    """Sphere (a polyp: convex, k < 0) and cylinder (the lumen: concave, k > 0), exactly
    blurred: the parallel-surface inverse brings the level set's curvature back to 1/R."""
    r_ball = _level_radius(R, sigma, 3)
    r_tube = _level_radius(R, sigma, 2)
    assert r_ball < r_tube < R  # both shrink; the ball twice as fast (first order)
    ball = undo_blur(_rotated(-1 / r_ball, -1 / r_ball, 0.4), None, sigma)
    tube = undo_blur(_rotated(1 / r_tube, 0.0, 1.1), None, sigma)
    k_ball, k_tube = _eig(ball), _eig(tube)
    # uncorrected: 1/r is 3-30 % too curved; corrected within 0.3 % x (sigma / R)^2 / 0.02
    tol = 0.15 * (sigma / R) ** 2
    assert abs(r_ball / R - 1) > 2 * tol
    np.testing.assert_allclose(k_ball, [-1 / R, -1 / R], rtol=tol)
    np.testing.assert_allclose(k_tube[0], 1 / R, rtol=tol)
    assert abs(k_tube[1]) < 1e-15
    # magnitudes decrease on both sides: the sign convention of the correction
    assert np.all(np.abs(k_ball) < 1 / r_ball) and k_tube[0] < 1 / r_tube


def test_undo_blur_is_frame_covariant_and_leaves_strong_blur_alone():
    a = _rotated(-0.4, 0.1, 0.0)
    b = _rotated(-0.4, 0.1, 0.9)
    hess_a = _rotated(0.02, -0.01, 0.0)
    hess_b = _rotated(0.02, -0.01, 0.9)
    np.testing.assert_allclose(_eig(undo_blur(a, hess_a, 0.7)), _eig(undo_blur(b, hess_b, 0.7)), rtol=1e-12)
    # a saddle so sharp that 1 + sigma^2 H k changes sign (no parallel pre-image): unchanged
    sharp = _rotated(3.0, -5.0, 0.3)
    np.testing.assert_array_equal(undo_blur(sharp, None, 1.0), sharp)
    assert blur_weight(np.array([0.5, 0.6, 0.7, 1.0]), 0.7).tolist() == pytest.approx([1.0, 0.8, 0.1, 0.0])
    assert blur_weight(np.array([np.nan]), 0.7)[0] == 0.0


def test_hessian_of_a_quadratic_field_is_exact():
    g = np.arange(-4.0, 4.01, 0.5)
    Y, X = np.meshgrid(g, g, indexing="ij")
    verts = np.column_stack([np.zeros(Y.size), Y.ravel(), X.ravel()])
    n = len(g)
    idx = np.arange(Y.size).reshape(n, n)
    a, b, c = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel()
    d = idx[1:, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    normals = np.tile([1.0, 0.0, 0.0], (len(verts), 1))
    y, x = verts[:, 1], verts[:, 2]
    field = 0.3 + 0.1 * y - 0.2 * x + 0.5 * (0.8 * y * y + 2 * 0.25 * y * x - 0.6 * x * x)
    ip, ix = mesh_adjacency(faces, len(verts))
    seeds = idx[6:11, 6:11].ravel()
    nb = pseudo_geodesic_neighbourhood(verts, ip, ix, 2.0, seeds=seeds)
    hess = hessian_of_field(verts, normals, field, nb, np.full(len(seeds), 2.0))
    # the frame of normal +z is e1 = +y... whichever it is, the tensor's invariants are exact
    A, B, C = hess.T
    np.testing.assert_allclose(A + C, 0.8 - 0.6, atol=1e-9)
    np.testing.assert_allclose(A * C - B * B, 0.8 * -0.6 - 0.25**2, atol=1e-9)


def test_off_is_bitwise_the_uncorrected_estimator():
    ph = pa.make_phantom("sphere5", "aniso", pa.NOISE_HU)
    surf = prepare_surface(ph.hu, spacing=ph.spacing, origin=ph.origin)
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    ip, ix = mesh_adjacency(f, len(v))
    seeds = np.arange(0, len(v), 7)
    base = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f)
    for off in (None, 0.0):
        again = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, psf_sigma=off)
        for k in ("k1", "k2", "H", "K", "radius", "n_samples"):
            np.testing.assert_array_equal(again[k], base[k])
    on = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, psf_sigma=0.7)
    assert not np.array_equal(on["H"], base["H"])
    with pytest.raises(ValueError, match="psf_sigma"):
        adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, psf_sigma=-1.0)
    with pytest.raises(ValueError, match="psf_sigma_mm"):
        estimate(v, n, f, "adaptive-psf", seeds=seeds)  # no sigma and no volume to measure it


def test_estimator_names():
    e = parse_estimator("adaptive-psf")
    assert e.kind == "adaptive" and e.psf and not parse_estimator("adaptive").psf
    assert e.radius_mm == pytest.approx(parse_estimator("adaptive").radius_mm + 5.0)
    assert parse_estimator("adaptive-psf@6").r1 == 6.0


def _air_tube(sigma, spacing, *, R=6.0, noise=20.0, seed=0):
    """Air cylinder (radius R, along y) in 40 HU tissue, edge blurred by sigma (erfc of the
    signed distance), with white noise."""
    lo = np.array([-(R + 6.0), -14.0, -(R + 6.0)])
    origin, shape = pa._grid(lo, -lo, spacing)
    z, y, x = pa._coords(origin, shape, spacing)
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    d = np.sqrt((Z - 0.31) ** 2 + (X + 0.12) ** 2)
    tissue = 1.0 - pa._phi(np.minimum(R - d, 12.0 - np.abs(Y - 0.17)), sigma)
    return pa._to_hu(tissue, noise, seed), origin


@pytest.mark.parametrize("sigma", [0.5, 1.0])
@pytest.mark.parametrize("grid", ["aniso", "iso"])
def test_sigma_recovered_on_volumes_of_known_blur(sigma, grid):
    sp = pa.GRIDS[grid]
    hu, origin = _air_tube(sigma, sp)
    surf = prepare_surface(hu, spacing=sp, origin=origin)
    prof = edge_profile(
        surf["clean"], surf["verts"], surf["normals"], spacing=sp, origin=origin, faces=surf["faces"]
    )
    got = psf_sigma(prof)
    assert abs(got["sigma_mm"] / sigma - 1.0) < 0.1  # measured: -2.6 to +7.8 % (docs/curvature.md)
    assert abs(got["contrast_hu"] / (pa.TISSUE_HU - pa.AIR_HU) - 1.0) < 0.05
    assert prof["count"].sum() > 5000


def test_profile_vertices_is_the_vertex_nearest_each_cells_centre():
    """Against a plain loop over the cells: per cell of the L grid, the vertex nearest the
    centre, a tie to the smallest z, then y, then x, whatever the numbering. Points on a
    0.1 mm lattice make many exact ties. Both forms: the dense grid over the bounding box, and
    the sort for a box too sparse for it (two clusters 10 m apart)."""
    from ctc_cad.tasks.psf import _cell_centre_picks_sorted

    rng = np.random.default_rng(3)
    dense = np.round(rng.normal(size=(4000, 3)) * 6.0, 1)
    sparse = dense + np.where(np.arange(len(dense)) % 2 == 0, 0.0, 1e4)[:, None]
    cloud = rng.normal(size=(3000, 3)) * 9.0 - 250.0  # no ties, negative cells
    cases = ((dense, 30), (dense, 400), (sparse, 400), (cloud, 300), (dense[:1], 10))
    for pts, n_sample in cases:
        got = profile_vertices(pts, None, n_sample)
        L = max(0.25, 0.25 * round(4.0 * np.sqrt(0.5 * len(pts) / n_sample)))
        best: dict = {}
        for i, p in enumerate(pts):
            cell = tuple(np.floor(p / L))
            key = (float(np.linalg.norm(p - (np.array(cell) + 0.5) * L)), *p)
            if cell not in best or key < best[cell][0]:
                best[cell] = (key, i)
        want = {tuple(pts[i]) for _, i in best.values()}
        assert {tuple(p) for p in pts[got]} == want and len(got) == len(best)
        np.testing.assert_array_equal(got, _cell_centre_picks_sorted(pts, L))
    bad = dense.copy()
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="finite"):
        profile_vertices(bad, None, 400)
        perm = rng.permutation(len(pts))
        assert {tuple(p) for p in pts[perm][profile_vertices(pts[perm], None, n_sample)]} == want


def test_profile_picks_sample_bands_of_a_long_colon_and_all_of_a_short_one():
    """The bands the sigma task reads: on a long surface (a tube over 11 bands of 40 mm) the
    picks of :func:`profile_vertices` in the 2nd, 5th, 8th and 11th band only; on a short one
    (5 bands) every pick; 6-8 bands every second, 9 every third (at least three bands). By
    position, whatever the numbering."""
    rng = np.random.default_rng(5)
    cases = (
        (0.0, 440.0, [1, 4, 7, 10]),  # 11 bands: every third
        (0.0, 200.0, [0, 1, 2, 3, 4]),  # 5: every band
        (0.0, 240.0, [1, 3, 5]),  # 6: every second
        (0.0, 320.0, [1, 3, 5, 7]),  # 8: every second
        (0.0, 360.0, [1, 4, 7]),  # 9: every third
        (-440.0, 0.0, [-10, -7, -4, -1]),  # bands below z = 0
    )
    for z0, z1, want_bands in cases:
        t = rng.uniform(0.0, 2 * np.pi, 20000)
        pts = np.column_stack([rng.uniform(z0, z1, len(t)), 20 * np.cos(t), 20 * np.sin(t)])
        pick, band = profile_picks(pts, None, 2000)
        every = profile_vertices(pts, None, 2000)
        np.testing.assert_array_equal(band, np.floor(pts[pick, 0] / 40.0))
        assert sorted(set(band.tolist())) == want_bands
        # exactly the full pick set's members in those bands
        np.testing.assert_array_equal(
            np.sort(pick), every[np.isin(np.floor(pts[every, 0] / 40.0), want_bands)]
        )
        # in (z, y, x) order: the same positions in the same order on any numbering
        assert np.array_equal(pick[np.lexsort(pts[pick].T[::-1])], pick)
        perm = rng.permutation(len(pts))
        moved = profile_picks(pts[perm], None, 2000)[0]
        assert np.array_equal(pts[perm][moved], pts[pick])


def test_edge_profile_independent_of_numbering_and_of_the_picked_subset():
    """A voxel equally near two vertices (common: voxel centres and marching-cubes vertices
    share a grid) goes to the one first in (z, y, x) order, not to whichever a k-d tree
    returns: the profile does not depend on the numbering, nor on the vertices the tree was
    built on (the workflow profiles one z band at a time). Here vertices on a 0.35 mm lattice
    and voxels on a 0.7 mm one tie often, and tied vertices have different normals."""
    rng = np.random.default_rng(4)
    sp = (0.7, 0.7, 0.7)
    shape = (40, 40, 40)
    hu = rng.normal(0.0, 300.0, size=shape)
    u = rng.normal(size=(3000, 3))
    v = np.round((14.0 + 6.0 * u / np.linalg.norm(u, axis=1, keepdims=True)) / 0.35) * 0.35
    v = np.unique(v, axis=0)
    n = rng.normal(size=v.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    kw = {"spacing": sp}
    pick = profile_vertices(v, None, 300)
    whole = edge_profile(hu, v, n, pick=pick, **kw)
    perm = rng.permutation(len(v))
    inv = np.argsort(perm)
    relabelled = edge_profile(hu, v[perm], n[perm], pick=inv[pick], **kw)
    upper = v[pick, 0] > np.median(v[pick, 0])
    summed = add_profiles(*[edge_profile(hu, v, n, pick=pick[m], **kw) for m in (upper, ~upper)])
    assert whole["count"].sum() > 10000
    for other in (relabelled, summed):  # the same voxels in the same bins (summed in another order)
        np.testing.assert_array_equal(other["count"], whole["count"])
        np.testing.assert_allclose(other["sum"], whole["sum"], rtol=1e-12)


def test_edge_profile_equals_a_brute_force_reference():
    """Every voxel of the box around each picked vertex (ceil(window / spacing) voxels each
    side of the voxel nearest it) within the window along its normal and 1.5 mm of the normal
    line, binned by its distance to the tangent plane of its nearest vertex within reach (ties:
    the first in (z, y, x) order), all found by brute force; the volume given as a region of a
    larger one (index_offset) gives the same."""
    rng = np.random.default_rng(11)
    sp = np.array([1.2, 0.7, 0.6])
    org = np.array([-3.0, 2.0, 1.5])
    shape = (24, 40, 44)
    hu = rng.normal(0.0, 300.0, size=shape)
    u = rng.normal(size=(1500, 3))
    v = (
        org
        + np.round((np.array([14.0, 14.0, 13.0]) + 6.0 * u / np.linalg.norm(u, axis=1, keepdims=True)) / 0.3)
        * 0.3
    )
    v = np.unique(v, axis=0)  # a 0.3 mm lattice: voxels equally near two vertices are common
    n = rng.normal(size=v.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pick = profile_vertices(v, None, 120)
    lo_w, hi_w = PROFILE_WINDOW_MM
    reach = max(-lo_w, hi_w)
    half = np.ceil(reach / sp).astype(int)
    edges = np.arange(lo_w, hi_w + 0.5 * PROFILE_BIN_MM, PROFILE_BIN_MM)
    count, total = np.zeros(len(edges) - 1), np.zeros(len(edges) - 1)
    for p in pick:
        c = np.rint((v[p] - org) / sp).astype(int)
        for dz in range(-half[0], half[0] + 1):
            for dy in range(-half[1], half[1] + 1):
                for dx in range(-half[2], half[2] + 1):
                    idx = c + (dz, dy, dx)
                    if np.any(idx < 0) or np.any(idx >= shape):
                        continue
                    x = org + idx * sp
                    rel = x - v[p]
                    t = rel @ n[p]
                    if not (lo_w <= t < hi_w and rel @ rel - t * t <= 1.5**2):
                        continue
                    dist = np.sqrt(((x - v) ** 2).sum(axis=1))
                    tied = np.flatnonzero(dist == dist.min())
                    q = tied[np.lexsort(v[tied].T[::-1])[0]]
                    if dist[q] >= reach:
                        continue
                    b = int(np.floor(((x - v[q]) @ n[q] - lo_w) / PROFILE_BIN_MM))
                    if 0 <= b < len(count):
                        count[b] += 1
                        total[b] += hu[tuple(idx)]
    assert count.sum() > 3000
    got = edge_profile(hu, v, n, spacing=sp, origin=org, pick=pick)
    lo = np.maximum(np.rint((v[pick] - org) / sp).astype(int).min(axis=0) - half, 0)  # all they reach
    assert np.all(lo > 0)
    part = edge_profile(
        hu[lo[0] :, lo[1] :, lo[2] :], v, n, spacing=sp, origin=org, pick=pick, index_offset=lo
    )
    for g in (got, part):
        np.testing.assert_array_equal(g["edges"], edges)
        np.testing.assert_array_equal(g["count"], count)
        np.testing.assert_allclose(g["sum"], total, rtol=1e-12, atol=1e-9)


def _effective_sigma(psf_mm, spacing):
    """The blur of the synthetic CT's edges: its partial-volume ramp (linear over w, the cube
    root of the voxel volume, along the normal: a box of variance w^2 / 12) then the Gaussian
    PSF; variances add, and the level set moves with the total (tasks.psf)."""
    w = float(np.cbrt(np.prod(spacing)))
    return float(np.sqrt(psf_mm**2 + w**2 / 12.0))


def test_sigma_recovered_on_the_synthetic_cohort():
    """The synthetic CT's own blur (partial volume plus a Gaussian of psf_mm on the voxel grid)."""
    from ctc_cad.tasks.phantom import cohort_plan, dataset_spec, patient_spec
    from ctc_cad.tasks.phantom.render import render

    plan = cohort_plan(4, seed=21)
    # psf_mm 0.744, 0.979, 0.981; a 2 mm tissue side reads the first 10 % low (the wall's fat),
    # a fixed 1 mm the last 12 % low (too little tissue for its effective sigma of 1.04 mm)
    for i, position in ((1, "supine"), (3, "supine"), (3, "prone")):
        ds = dataset_spec(patient_spec(plan[i], scale="test"), position)
        hu, _ = render(ds)
        sp, org = tuple(ds["spacing"]), tuple(ds["origin"])
        surf = prepare_surface(hu, spacing=sp, origin=org)
        prof = edge_profile(
            surf["clean"], surf["verts"], surf["normals"], spacing=sp, origin=org, faces=surf["faces"]
        )
        got = psf_sigma(prof)
        want = _effective_sigma(ds["acquisition"]["psf_mm"], sp)
        assert abs(got["sigma_mm"] / want - 1.0) < 0.05, (got["sigma_mm"], want)


def _run(ph, methods=("adaptive", "adaptive-psf")):
    surf, seeds, truth = pa.surface_and_targets(ph)
    kw = {"seeds": seeds, "volume": surf["clean"], "spacing": ph.spacing, "origin": ph.origin}
    out = {m: estimate(surf["verts"], surf["normals"], surf["faces"], m, **kw) for m in methods}
    return out, truth


def _med_rel(est, truth):
    return float(np.median(np.abs(est["H"] - truth["H"]) / np.abs(truth["H"])))


@pytest.mark.parametrize("grid", ["aniso", "iso"])
def test_corrected_sphere2_5_meets_8_percent(grid):
    """The 2.5 mm polyp: its level set is 9 % more curved than the ball; corrected, adaptive
    reads the ball (full run: 1.4-3.0 % against 8.0-10.3 % uncorrected)."""
    out, truth = _run(pa.make_phantom("sphere2.5", grid, pa.NOISE_HU))
    raw, psf = _med_rel(out["adaptive"], truth), _med_rel(out["adaptive-psf"], truth)
    assert psf <= 0.04 < 0.08 <= raw + 0.005
    assert abs(out["adaptive-psf"]["psf_sigma"][0] / pa.PSF_MM - 1.0) < 0.05
    assert np.all(np.isfinite(out["adaptive-psf"]["H"]))


def _exact_tube(R, sigma, spacing, half_len=12.0):
    """Air cylinder (radius R, along y, |y| < half_len) in tissue, exactly Gaussian-blurred: the
    indicator is disc x interval, so its blur is the disc's (noncentral chi-square) times the
    interval's (erf). (The benchmark's tube and torus use erfc of the signed distance, whose
    0.5 level is the true surface: no curvature shift, nothing to correct.)"""
    lo = np.array([-(R + 6.0), -(half_len + 4.0), -(R + 6.0)])
    origin, shape = pa._grid(lo, -lo, spacing)
    z, y, x = pa._coords(origin, shape, spacing)
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    c = np.array([0.31, 0.17, -0.12])
    rho2 = (Z - c[0]) ** 2 + (X - c[2]) ** 2
    disc = stats.ncx2.cdf(R**2 / sigma**2, 2, rho2 / sigma**2)
    span = pa._phi(half_len - np.abs(Y - c[1]), sigma)
    hu = pa._to_hu(1.0 - disc * span, 0.0, 0)

    def truth(v):
        q = v - c
        dist = np.abs(np.sqrt(q[:, 0] ** 2 + q[:, 2] ** 2) - R)
        use = (dist < pa.NEAR_MM) & (np.abs(q[:, 1]) < half_len - pa.END_MARGIN_MM)
        return pa._truth_dict(np.full(len(v), 1.0 / R), np.zeros(len(v)), dist, use)

    return pa.Phantom("tube", hu, tuple(spacing), origin, truth)


def _blurred_torus(R, r, sigma, spacing):
    """Air torus in tissue, blurred by a Gaussian filter of the supersampled indicator."""
    m = 5.0
    lo = np.array([-(r + m), -(R + r + m), -(R + r + m)])
    origin, shape = pa._grid(lo, -lo, spacing)
    c = pa.OFFSET

    def sd_air(Z, Y, X):
        rho = np.sqrt((Y - c[1]) ** 2 + (X - c[2]) ** 2)
        return r - np.sqrt((rho - R) ** 2 + (Z - c[0]) ** 2)

    hu = pa._to_hu(1.0 - pa._supersampled(sd_air, origin, shape, spacing, sigma), 0.0, 0)
    truth = pa.torus(spacing, noise=0.0, R=R, r=r).truth
    return pa.Phantom("torus", hu, tuple(spacing), origin, truth)


def test_corrected_closer_on_a_narrow_tube_and_torus_of_known_blur():
    """Concave (lumen) shapes, exactly blurred, noise-free, 0.7 mm iso: an air tube of radius
    3 mm at sigma 0.7 mm (its level set 2.8 % more curved; measured 2.7 -> 0.8 %) and an air
    torus (ring 10 mm, tube 4 mm) at sigma 1.0 mm (measured 2.5 -> 1.6 %). At sigma 0.7 mm the
    same torus reads 1.35 % uncorrected and 1.64 % corrected: adaptive alone reads it about
    1 % flat (a curvature that varies over the patch, docs/curvature.md), which then cancels
    part of the blur."""
    out, truth = _run(_exact_tube(3.0, 0.7, pa.GRIDS["iso"]))
    raw, psf = _med_rel(out["adaptive"], truth), _med_rel(out["adaptive-psf"], truth)
    assert psf < raw and psf <= 0.01 and raw > 0.015
    out, truth = _run(_blurred_torus(10.0, 4.0, 1.0, pa.GRIDS["iso"]))
    raw, psf = _med_rel(out["adaptive"], truth), _med_rel(out["adaptive-psf"], truth)
    assert psf < raw and psf <= 0.02
    bias = {m: np.median((out[m]["H"] - truth["H"]) / truth["H"]) for m in out}
    assert abs(bias["adaptive-psf"]) < abs(bias["adaptive"])
    assert abs(out["adaptive-psf"]["psf_sigma"][0] - 1.0) < 0.05


def test_fold_crest_left_as_measured():
    """A 2.5 mm fold crest (sigma |k| > 0.5): the first-order inverse does not apply there."""
    out, truth = _run(pa.make_phantom("fold", "aniso", pa.NOISE_HU))
    a, p = out["adaptive"], out["adaptive-psf"]
    sharp = np.maximum(np.abs(a["k1"]), np.abs(a["k2"])) * p["psf_sigma"][0] >= 0.5
    assert sharp.mean() > 0.5
    np.testing.assert_array_equal(p["H"][sharp], a["H"][sharp])


def _relabelled(verts, normals, faces, seed):
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(verts))
    inv = np.argsort(perm)
    f2 = np.roll(inv[faces][rng.permutation(len(faces))], rng.integers(1, 3), axis=1)
    return verts[perm], normals[perm], f2, inv


def test_numbering_invariance():
    ph = pa.make_phantom("sphere2.5", "aniso", pa.NOISE_HU)
    surf = prepare_surface(ph.hu, spacing=ph.spacing, origin=ph.origin)
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    v2, n2, f2, inv = _relabelled(v, n, f, seed=5)
    kw = {"volume": surf["clean"], "spacing": ph.spacing, "origin": ph.origin}
    a = estimate(v, n, f, "adaptive-psf", **kw)
    b = estimate(v2, n2, f2, "adaptive-psf", **kw)
    assert a["psf_sigma"][0] == pytest.approx(b["psf_sigma"][0], rel=1e-12)
    ha, hb = a["H"], b["H"][inv]
    np.testing.assert_array_equal(np.isfinite(ha), np.isfinite(hb))
    ok = np.isfinite(ha)
    assert ok.mean() > 0.99
    assert np.max(np.abs(ha[ok] - hb[ok]) / np.abs(ha[ok])) <= 1e-9


def test_chunked_equals_unchunked():
    h = 0.7
    g = np.arange(-8.0, 8.01, h)
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    r = np.sqrt(((Z - 0.13) / 6.0) ** 2 + ((Y + 0.21) / 4.5) ** 2 + ((X - 0.07) / 3.5) ** 2)
    v, f, _, _ = marching_cubes(r, 1.0, spacing=(h,) * 3)
    v = v.astype(np.float64) + g[0]
    n = mesh_vertex_normals(v, f)
    est = parse_estimator("adaptive-psf")
    whole = estimate(v, n, f, est, psf_sigma_mm=0.7)
    merged = chunked_estimate(v, n, f, est, n_chunks=5, psf_sigma_mm=0.7)
    for key in ("k1", "k2", "H", "K"):
        np.testing.assert_allclose(merged[key], whole[key], rtol=1e-10, atol=1e-12, equal_nan=True)
    assert not np.allclose(whole["H"], estimate(v, n, f, "adaptive")["H"])
    # the workflow's form: the chunks' sigma-free terms merged, then corrected, is the chunks
    # run with sigma known, bit for bit (and sigma 0 is the uncorrected estimator)
    ids, terms = [], []
    for p in chunk_parts(v, f, est, n_chunks=5):
        mesh = SurfaceMesh(verts=v[p["vertex_ids"]], faces=p["faces"], normals=n[p["vertex_ids"]])
        ids.append(p["own_ids"])
        terms.append({k: x for k, x in blur_terms(mesh, est, seeds=p["own"]).items() if k != "seeds"})
    late = with_sigma(est, meshchunks.merge_chunk_values(len(v), ids, terms), 0.7)
    for key in ("k1", "k2", "H", "K"):
        np.testing.assert_array_equal(late[key], merged[key])
    assert np.all(late["psf_sigma"] == 0.7)
    off = with_sigma(est, meshchunks.merge_chunk_values(len(v), ids, terms), 0.0)
    np.testing.assert_array_equal(
        off["H"], chunked_estimate(v, n, f, parse_estimator("adaptive"), n_chunks=5)["H"]
    )
    with pytest.raises(ValueError, match="adaptive-psf's"):
        blur_terms(SurfaceMesh(verts=v, faces=f, normals=n), "adaptive")


def test_workflow_measures_sigma_once_and_equals_the_unchunked_pipeline(tmp_path):
    """``ctc-cad run --methods adaptive-psf``: the dataset's sigma is measured once from the
    store, slab by slab (workflows.dataset), and the chunked result equals the unchunked
    ``surface_curvature`` (which measures it on the whole cleansed volume)."""
    import xarray as xr

    from ctc_cad.storage.volume import open_volume
    from ctc_cad.tasks.pipeline import surface_curvature
    from ctc_cad.workflows.cohort import run_cohort
    from ctc_cad.workflows.synth import synth_cohort

    store = sorted(synth_cohort(tmp_path / "data", patients=1, seed=11, scale="test"))[0]
    # the chunks do not wait for the sigma task: only the merge reads it
    g = dataset_graph(store, tmp_path / "g", parse_methods("adaptive-psf"), finish=False)
    merge = g["merged"]["adaptive-psf"]
    deps = merge.__dask_graph__().get_all_dependencies()

    def upstream(key):
        seen, todo = set(), [key]
        while todo:
            for d in deps[todo.pop()] - seen:
                seen.add(d)
                todo.append(d)
        return seen

    chunks = [k for k in deps if str(k).startswith("curvature-adaptive-psf-")]
    assert len(chunks) >= 2 and g["psf"].key in deps[merge.key]
    assert not any(g["psf"].key in upstream(k) for k in chunks)
    summary = run_cohort(
        [store],
        tmp_path / "out",
        methods="adaptive,adaptive-psf",
        scheduler="synchronous",
        chunk_mm=40.0,
        progress=False,
    )
    assert summary["n_failed"] == 0
    vol = open_volume(store)
    ref = surface_curvature(
        vol.values, spacing=vol.attrs["spacing"], origin=vol.attrs["origin"], methods="adaptive-psf"
    )
    with xr.open_zarr(tmp_path / "out" / vol.attrs["dataset_id"] / "curvature.zarr") as ds:
        got = ds.sel(estimator="adaptive-psf").load()
        raw = ds.sel(estimator="adaptive").load()
    for key in ("k1", "k2", "H", "K"):
        np.testing.assert_allclose(
            got[key].values, ref["adaptive-psf"][key], rtol=1e-9, atol=1e-12, equal_nan=True
        )
    sigma = got["psf_sigma"].values
    assert np.all(sigma == sigma[0]) and sigma[0] == pytest.approx(
        ref["adaptive-psf"]["psf_sigma"][0], rel=1e-9
    )
    made = _effective_sigma(vol.attrs["ground_truth"]["acquisition"]["psf_mm"], vol.attrs["spacing"])
    assert abs(sigma[0] / made - 1.0) < 0.1
    # the sigma task's time is counted (timing.csv's psf row) and its value in complete.json
    record = json.loads((tmp_path / "out" / vol.attrs["dataset_id"] / "complete.json").read_text())
    assert record["timing"]["psf"] > 0 and record["psf_sigma_mm"] == sigma[0]
    assert "curvature:adaptive" in record["timing"]
    stages = [r["stage"] for r in csv.DictReader(open(tmp_path / "out" / "timing.csv"))]
    assert "psf" in stages
    assert not np.allclose(got["H"].values, raw["H"].values)


def test_applied_sigma_range_is_inclusive():
    from ctc_cad.tasks.psf import SIGMA_RANGE_MM, applied_sigma

    lo, hi = SIGMA_RANGE_MM
    assert applied_sigma(lo) == (lo, None) and applied_sigma(hi) == (hi, None)
    for s in (lo * 0.99, hi * 1.01, float("inf"), None):
        sigma, note = applied_sigma(s)
        assert sigma == 0.0 and "left uncorrected" in note


# the fit itself is bounded to 0.05-3 mm: 0.1 and 2.8 are values it can return
@pytest.mark.parametrize("measured", [float("nan"), 0.1, 2.8])
def test_unmeasurable_sigma_leaves_the_dataset_uncorrected_and_says_so(
    tmp_path, monkeypatch, capsys, measured
):
    """A blur that cannot be measured (the fit fails: NaN) or is no CT's (0.1, 2.8 mm) must not
    fail the dataset now that adaptive-psf is the default: its values are adaptive's, bitwise,
    and complete.json, summary.json, stderr and the dataset's report page say why."""
    import xarray as xr

    from ctc_cad.tasks import psf as psf_mod
    from ctc_cad.workflows.cohort import run_cohort
    from ctc_cad.workflows.report import dataset_page_name
    from ctc_cad.workflows.synth import synth_cohort

    real = psf_mod.psf_sigma
    monkeypatch.setattr(psf_mod, "psf_sigma", lambda prof, **kw: {**real(prof, **kw), "sigma_mm": measured})
    store = sorted(synth_cohort(tmp_path / "data", patients=1, seed=11, scale="test"))[0]
    summary = run_cohort(
        [store], tmp_path / "out", methods="adaptive,adaptive-psf", scheduler="synchronous", progress=False
    )
    assert summary["n_failed"] == 0
    (did,) = summary["datasets"]
    record = json.loads((tmp_path / "out" / did / "complete.json").read_text())
    assert record["psf_sigma_mm"] is None and "left uncorrected" in record["psf_note"]
    assert record["psf_measured_mm"] == (None if np.isnan(measured) else measured)
    assert summary["datasets"][did]["psf_note"] == record["psf_note"]
    assert f"dataset {did}: {record['psf_note']}" in capsys.readouterr().err
    page = (tmp_path / "out" / "datasets" / dataset_page_name(did)).read_text()
    assert "PSF correction" in page and "left uncorrected" in page
    with xr.open_zarr(tmp_path / "out" / did / "curvature.zarr") as ds:
        got, raw = ds.sel(estimator="adaptive-psf").load(), ds.sel(estimator="adaptive").load()
    np.testing.assert_array_equal(got["H"].values, raw["H"].values)
    assert np.all(got["psf_sigma"].values == 0.0)


def test_unmeasurable_sigma_in_the_pipeline_warns_and_leaves_it_uncorrected(monkeypatch):
    from ctc_cad.tasks import psf as psf_mod

    ph = pa.make_phantom("sphere5", "aniso", pa.NOISE_HU)
    surf = prepare_surface(ph.hu, spacing=ph.spacing, origin=ph.origin)
    kw = {
        "volume": surf["clean"],
        "spacing": ph.spacing,
        "origin": ph.origin,
        "seeds": np.arange(0, len(surf["verts"]), 3),
    }
    measured = estimate(surf, "adaptive-psf", **kw)
    assert 0.6 < measured["psf_sigma"][0] < 0.8  # made with 0.7 mm
    monkeypatch.setattr(psf_mod, "psf_sigma", lambda prof, **k: {"sigma_mm": float("nan")})
    with pytest.warns(UserWarning, match="could not be measured"):
        off = estimate(surf, "adaptive-psf", **kw)
    np.testing.assert_array_equal(off["H"], estimate(surf, "adaptive", **kw)["H"])
    assert np.all(off["psf_sigma"] == 0.0) and not np.array_equal(off["H"], measured["H"])


@pytest.mark.parametrize("axis", [0, 2])
def test_agrees_on_an_axis_flipped_volume(axis):
    """The issue's flip protocol (tests/test_invariance.py): a CT-like tube (R = 6 mm,
    1.5 x 0.7 x 0.7 mm, 20 HU) and its mirror image (a different triangulation), sigma
    measured on each: adaptive-psf agrees to <= 1 % median |dH| / |H| on the wall."""
    from scipy.spatial import cKDTree

    ph = pa.tube(pa.GRIDS["aniso"], R=6.0, length=24.0)
    kw = {"spacing": ph.spacing, "origin": ph.origin}
    surf = prepare_surface(ph.hu, **kw)
    surf2 = prepare_surface(np.ascontiguousarray(np.flip(ph.hu, axis=axis)), **kw)
    lo = ph.origin[axis]
    hi = ph.origin[axis] + (ph.hu.shape[axis] - 1) * ph.spacing[axis]
    back = surf2["verts"].copy()
    back[:, axis] = lo + hi - back[:, axis]
    dist, match = cKDTree(surf["verts"]).query(back)
    q = surf["verts"] - pa.OFFSET
    wall = (np.abs(np.hypot(q[:, 0], q[:, 2]) - 6.0) < 1.0) & (np.abs(q[:, 1]) < 8.0)
    a = estimate(surf, "adaptive-psf", volume=surf["clean"], **kw)
    b = estimate(surf2, "adaptive-psf", volume=surf2["clean"], **kw)
    assert a["psf_sigma"][0] == pytest.approx(b["psf_sigma"][0], rel=0.02)
    ok = (dist < 1e-6) & wall[match]
    assert ok.sum() > 500
    rel = np.abs(a["H"][match[ok]] - b["H"][ok]) / np.abs(a["H"][match[ok]])
    assert np.median(rel) <= 0.01


def test_compiled_correction_is_the_weighted_undo_blur():
    """``apply_blur`` (one compiled pass, the merge task's) is ``undo_blur`` weighted by
    ``blur_weight`` bit for bit: random shape operators with failed rows (NaN), saddles too
    sharp for the parallel term (det <= 0.05), weights 0, partial and 1, missing and infinite
    Hessians; a seed of weight 0 keeps its measurement and never reads its Hessian."""
    rng = np.random.default_rng(5)
    n = 4000
    Sop = rng.normal(0.0, 0.4, (n, 3)) * rng.choice([0.05, 0.5, 2.0], (n, 1))
    Sop[:40] = np.nan
    Sop[40:80] = [[3.0, 0.0, -5.0]]  # no parallel pre-image (det <= 0.05) at sigma 0.7 and 1.4
    hess = rng.normal(0.0, 0.02, (n, 3))
    hess[rng.random(n) < 0.2] = np.nan
    hess[80:90, 1] = np.inf
    for sigma in (0.35, 0.7, 1.4):
        a, b, c = Sop.T
        H = 0.5 * (a + c)
        kmax = np.abs(H) + np.sqrt(np.maximum(H * H - (a * c - b * b), 0.0))
        w = blur_weight(kmax, sigma)
        assert (w == 0).any() and (w == 1).any() and ((w > 0) & (w < 1)).any()
        with np.errstate(over="ignore"):  # sigma^2 times nan_to_num's image of inf
            ref = Sop + w[:, None] * (undo_blur(Sop, np.where((w > 0)[:, None], hess, np.nan), sigma) - Sop)
        got = apply_blur(Sop, hess, sigma)
        nan = np.isnan(ref)
        np.testing.assert_array_equal(np.isnan(got), nan)  # bit for bit where not NaN (-0 != +0)
        np.testing.assert_array_equal(got[~nan].view(np.uint64), ref[~nan].view(np.uint64))
        off = w == 0
        np.testing.assert_array_equal(got[off], Sop[off])
        poked = hess.copy()
        poked[off] = 1e6  # never read where the weight is 0
        np.testing.assert_array_equal(apply_blur(Sop, poked, sigma), got)
    # sigma 0: blur_weight's image of an infinite |k|max is the largest double, not inf
    inf_row = np.array([[np.inf, 0.0, 1.0]])
    with np.errstate(invalid="ignore", over="ignore"):
        a, b, c = inf_row.T
        H = 0.5 * (a + c)
        kmax = np.abs(H) + np.sqrt(np.maximum(H * H - (a * c - b * b), 0.0))
        w = blur_weight(kmax, 0.0)
        ref0 = inf_row + w[:, None] * (undo_blur(inf_row, np.full((1, 3), np.nan), 0.0) - inf_row)
    np.testing.assert_array_equal(apply_blur(inf_row, np.zeros((1, 3)), 0.0), ref0)
    with pytest.raises(ValueError, match=r"\(S, 3\)"):
        apply_blur(Sop[:, :2], hess[:, :2], 0.7)
