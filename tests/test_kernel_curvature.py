"""Kernel-method isosurface curvature: implicit quadratics, CT-like ball, units (docs/methods.md §e5, e6, e9)."""

import numpy as np
import pytest
from scipy import special

from ctc_cad.tasks.deriche import derivatives_at, filter_halo, volume_derivatives
from ctc_cad.tasks.isosurface import DEFAULT_EPS, isosurface_curvature, kernel_curvature

SPACING = np.array([1.5, 0.7, 0.7])


def grid_mm(shape, spacing, centre):
    return np.stack(np.indices(shape, dtype=float), -1) * spacing - centre


def interior_curvature(vol, spacing, reading="E"):
    d = volume_derivatives(vol, spacing=spacing, reading=reading)
    hz, hy, hx = filter_halo(spacing, interpolation="nearest")
    sl = (slice(hz, -hz), slice(hy, -hy), slice(hx, -hx))
    g = np.moveaxis(d["g"], 0, -1)[sl]
    hess = np.empty(g.shape + (3,))
    for name, (i, j) in zip(
        ("zz", "yy", "xx", "zy", "zx", "yx"), ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)), strict=True
    ):
        hess[..., i, j] = hess[..., j, i] = d[name][sl]
    return isosurface_curvature(g, hess, eps=1e-6), sl


SHAPE = (12, 22, 24)
CENTRE = np.array([8.3, 7.4, 8.1])  # mm, off the voxel grid


@pytest.mark.parametrize("reading", ("E", "A", "B"))
def test_implicit_sphere_exact(reading):
    x = grid_mm(SHAPE, SPACING, CENTRE)
    r2 = (x**2).sum(-1)
    out, sl = interior_curvature(25.0 - r2, SPACING, reading)
    r = np.sqrt(r2[sl])
    ok = r > 0.5
    assert ok.sum() > 500
    np.testing.assert_allclose(out["H"][ok], -1 / r[ok], rtol=1e-10)
    np.testing.assert_allclose(out["K"][ok], 1 / r[ok] ** 2, rtol=1e-9)
    np.testing.assert_allclose(out["k1"][ok], -1 / r[ok], rtol=1e-6)  # sqrt of ~0 costs digits
    np.testing.assert_allclose(out["k2"][ok], -1 / r[ok], rtol=1e-6)
    np.testing.assert_allclose(out["grad_norm"][ok], 2 * r[ok], rtol=1e-12)
    # inverted sphere (air ball in tissue): H_L = +1/r
    inv, _ = interior_curvature(r2 - 25.0, SPACING, reading)
    np.testing.assert_allclose(inv["H"][ok], 1 / r[ok], rtol=1e-10)
    np.testing.assert_allclose(inv["K"][ok], 1 / r[ok] ** 2, rtol=1e-9)


def test_implicit_cylinder_exact():
    # axis along z: I = R² - x² - y²; anisotropic spacing in the cross-section plane too
    sp = np.array([0.9, 0.6, 0.8])
    x = grid_mm(SHAPE, sp, CENTRE)
    rho = np.sqrt(x[..., 1] ** 2 + x[..., 2] ** 2)
    out, sl = interior_curvature(16.0 - rho**2, sp)
    rho = rho[sl]
    ok = rho > 0.5
    np.testing.assert_allclose(out["H"][ok], -1 / (2 * rho[ok]), rtol=1e-10)
    np.testing.assert_allclose(out["K"][ok], 0, atol=1e-12)
    np.testing.assert_allclose(out["k1"][ok], 0, atol=1e-10)
    np.testing.assert_allclose(out["k2"][ok], -1 / rho[ok], rtol=1e-10)
    si = 2 * (out["k2"] - out["k1"]) / (out["k2"] + out["k1"])
    np.testing.assert_allclose(si[ok], 2, atol=1e-9)


def test_tilted_cylinder_exact():
    # axis along a general direction: tests the off-diagonal terms of S and adj(H)
    a = np.array([0.5, -0.3, 0.8])
    a /= np.linalg.norm(a)
    x = grid_mm(SHAPE, SPACING, CENTRE)
    rho2 = (x**2).sum(-1) - (x @ a) ** 2
    out, sl = interior_curvature(9.0 - rho2, SPACING)
    rho = np.sqrt(rho2[sl])
    ok = rho > 0.5
    np.testing.assert_allclose(out["H"][ok], -1 / (2 * rho[ok]), rtol=1e-9)
    np.testing.assert_allclose(out["K"][ok], 0, atol=1e-10)
    np.testing.assert_allclose(out["k2"][ok], -1 / rho[ok], rtol=1e-9)


def test_saddle_at_origin():
    # I = z - x² + y² at the origin: g = (1, 0, 0), surface z = x² - y²: H = 0, K = -4, k = ±2
    g = np.array([1.0, 0.0, 0.0])
    hess = np.diag([0.0, 2.0, -2.0])
    out = isosurface_curvature(g, hess, eps=0.5)
    np.testing.assert_allclose(isosurface_curvature(100 * g, 100 * hess)["K"], -4)  # scale-free
    assert out["H"] == pytest.approx(0, abs=1e-15)
    assert out["K"] == pytest.approx(-4)
    assert out["k1"] == pytest.approx(2) and out["k2"] == pytest.approx(-2)
    # and from the filtered volume, at the voxel closest to the origin
    sp = np.array([1.5, 0.7, 0.7])
    x = grid_mm(SHAPE, sp, np.array([6.0, 7.0, 7.0]))  # voxel (4, 10, 10) is the origin
    vol = 100 * (x[..., 0] - x[..., 2] ** 2 + x[..., 1] ** 2)
    res = kernel_curvature(vol, [[6.0, 7.0, 7.0]], spacing=sp)
    assert res["H"][0] == pytest.approx(0, abs=1e-10)
    assert res["K"][0] == pytest.approx(-4, rel=1e-10)
    assert res["k1"][0] == pytest.approx(2, rel=1e-10)
    assert res["k2"][0] == pytest.approx(-2, rel=1e-10)


def test_rotation_invariance_and_sign_flip():
    rng = np.random.default_rng(8)
    g = rng.normal(size=(50, 3)) * 100
    q = rng.normal(size=(50, 3, 3)) * 20
    hess = q + np.swapaxes(q, 1, 2)
    ref = isosurface_curvature(g, hess)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    out = isosurface_curvature(g @ rot.T, rot @ hess @ rot.T)
    for key in ("H", "K", "k1", "k2", "grad_norm"):
        np.testing.assert_allclose(out[key], ref[key], rtol=1e-9, atol=1e-12)
    # I -> -I: H_L changes sign, K does not, k1/k2 negate and swap
    neg = isosurface_curvature(-g, -hess)
    np.testing.assert_allclose(neg["H"], -ref["H"], rtol=1e-12)
    np.testing.assert_allclose(neg["K"], ref["K"], rtol=1e-12)
    np.testing.assert_allclose(neg["k1"], -ref["k2"], rtol=1e-9, atol=1e-12)
    assert np.all(ref["k1"] >= ref["k2"])
    # mean of the principal curvatures and product where real
    real = ref["H"] ** 2 >= ref["K"]
    np.testing.assert_allclose((ref["k1"] * ref["k2"])[real], ref["K"][real], rtol=1e-8)


def test_nan_below_eps():
    g = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 0.0, 5.0]])
    hess = np.tile(np.diag([-2.0, -2.0, -2.0]), (3, 1, 1))
    out = isosurface_curvature(g, hess, eps=3.0)
    assert np.isnan(out["H"][:2]).all() and np.isnan(out["k1"][:2]).all()
    assert np.isnan(out["K"][:2]).all() and np.isnan(out["k2"][:2]).all()
    assert out["H"][2] == pytest.approx(-2 * 2 * 25 / (2 * 125))  # S = 25·(-4), H = S/(2|g|³)
    np.testing.assert_allclose(out["grad_norm"], [0, 2, 5])
    assert DEFAULT_EPS > 0
    # a flat volume has no surface
    flat = kernel_curvature(np.full((8, 12, 12), -1000, np.int16), [[5.0, 4.0, 4.0]], spacing=SPACING)
    assert np.isnan(flat["H"]).all() and flat["grad_norm"][0] < 1e-9


# ---------------------------------------------------------------- e6: CT-like ball


def erfc_ball(radius, spacing, psf=0.6, margin=5.0):
    shape = tuple(int(np.ceil((2 * (radius + margin)) / s)) + 1 for s in spacing)
    centre = (np.array(shape) - 1) / 2 * spacing + np.array([0.31, 0.17, -0.12])
    x = grid_mm(shape, spacing, centre)
    r = np.sqrt((x**2).sum(-1))
    vol = -1000 + 1000 * 0.5 * special.erfc((r - radius) / (np.sqrt(2) * psf))
    return vol, r


@pytest.fixture(scope="module")
def ball():
    vol, r = erfc_ball(5.0, SPACING)
    shell = np.abs(r - 5.0) < 0.35
    idx = np.argwhere(shell)
    return vol, r[shell], idx * SPACING


def test_ct_ball_sign_and_band(ball):
    vol, r, verts = ball
    out = kernel_curvature(vol.astype(np.int16), verts, spacing=SPACING)
    assert len(r) > 100
    assert np.all(out["H"] < 0)  # every shell voxel
    assert np.all(out["K"] > 0) and np.all(out["k1"] < 0)
    ratio = out["H"] * (-r)
    # docs/methods.md §a5: reading E, 9x9x3, R = 5 mm: 0.952 (centre offset dependent)
    assert 0.92 < ratio.mean() < 1.00
    assert ratio.std() < 0.15
    # readings A and B overshoot (§a5: 1.10-1.13)
    for reading in ("A", "B"):
        other = kernel_curvature(vol, verts, spacing=SPACING, reading=reading)
        assert 1.05 < np.mean(other["H"] * (-r)) < 1.2
    # the edge gradient sets the eps scale: eps is ~1 % of it
    assert 0.005 < DEFAULT_EPS / np.median(out["grad_norm"]) < 0.02


def test_units_cm_is_ten_times_mm(ball):
    vol, r, verts = ball
    origin = np.array([-3.0, 2.0, 11.0])
    mm = kernel_curvature(vol, verts + origin, spacing=SPACING, origin=origin)
    cm = kernel_curvature(
        vol, (verts + origin) / 10, spacing=SPACING / 10, origin=origin / 10, eps=DEFAULT_EPS * 10
    )
    np.testing.assert_allclose(cm["H"], 10 * mm["H"], rtol=1e-10)
    np.testing.assert_allclose(cm["K"], 100 * mm["K"], rtol=1e-10)
    np.testing.assert_allclose(cm["grad_norm"], 10 * mm["grad_norm"], rtol=1e-10)
    # a 10 mm polyp sits inside the paper's window -8 <= H <= -1 cm⁻¹
    assert np.all((cm["H"] > -8) & (cm["H"] < -1))


def test_kernel_curvature_trilinear_matches_voxels(ball):
    vol, r, verts = ball
    # a shift of origin by whole voxels is the same as moving the vertices
    a = kernel_curvature(vol, verts, spacing=SPACING)
    b = kernel_curvature(vol, verts + SPACING * [1, 2, 3], spacing=SPACING, origin=SPACING * [1, 2, 3])
    np.testing.assert_allclose(a["H"], b["H"], rtol=1e-12)
    # sub-voxel vertices: between the voxel values
    half = kernel_curvature(vol, verts + SPACING * 0.5 * np.array([0, 0, 1]), spacing=SPACING)
    assert np.all(half["H"] < 0)


def test_bad_input():
    with pytest.raises(ValueError, match="hess"):
        isosurface_curvature(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="g must"):
        isosurface_curvature(np.zeros((4, 2)), np.zeros((4, 2, 3)))
    with pytest.raises(ValueError, match="eps"):
        isosurface_curvature(np.ones(3), np.eye(3), eps=-1)
    with pytest.raises(ValueError, match="verts_mm"):
        kernel_curvature(np.zeros((5, 5, 5)), np.zeros((3, 2)), spacing=(1, 1, 1))
    with pytest.raises(ValueError, match="origin"):
        kernel_curvature(np.zeros((5, 5, 5)), np.zeros((3, 3)), spacing=(1, 1, 1), origin=(0, 0))
    with pytest.raises(ValueError, match="outside"):
        kernel_curvature(np.zeros((5, 5, 5)), [[0, 0, 9.0]], spacing=(1, 1, 1))


def test_marching_cubes_vertices_of_ct_ball():
    # sub-voxel mesh vertices (trilinear path) on the -500 HU isosurface of the ball
    from skimage.measure import marching_cubes

    vol, r = erfc_ball(5.0, SPACING)
    verts, _, _, _ = marching_cubes(vol, level=-500.0, spacing=tuple(SPACING))
    out = kernel_curvature(vol, verts, spacing=SPACING)
    centre = (np.array(vol.shape) - 1) / 2 * SPACING + np.array([0.31, 0.17, -0.12])
    rv = np.linalg.norm(verts - centre, axis=1)
    assert len(verts) > 300 and np.abs(rv - 5.0).max() < 0.2
    assert np.all(out["H"] < 0) and not np.isnan(out["H"]).any()
    ratio = out["H"] * -rv
    assert 0.92 < ratio.mean() < 1.0
    # lumen normal -g/|g| points out of the ball, toward the air
    g, _ = derivatives_at(vol, verts / SPACING, spacing=SPACING)
    n_lumen = -g / np.linalg.norm(g, axis=1, keepdims=True)
    radial = (verts - centre) / rv[:, None]
    assert np.all(np.einsum("ij,ij->i", n_lumen, radial) > 0.95)
