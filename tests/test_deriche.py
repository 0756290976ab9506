"""Deriche filters: moments, IIR reference, signs, exact derivatives, point path (docs/methods.md §e1-e4)."""

import numpy as np
import pytest
from scipy import ndimage

from ctc_cad.tasks.deriche import (
    DERIVATIVES,
    choose_taps_z,
    derivatives_at,
    filter_halo,
    fir_kernel,
    gradient_at,
    iir_deriche,
    kernel_table,
    volume_derivatives,
)

ALPHAS = (0.1, 0.7, 1.5)
TAPS = (3, 5, 7, 9, 11, 73)
SPACING = (1.5, 0.7, 0.7)


def closed_form(alpha, order, n):
    """§a2 discrete kernels, convolution form h(n)."""
    e = np.exp(-alpha)
    a = np.abs(n)
    if order == 0:
        k0 = (1 - e) ** 2 / (1 + 2 * alpha * e - e * e)
        return k0 * (1 + alpha * a) * np.exp(-alpha * a)
    if order == 1:
        c1 = (1 - e) ** 3 / (2 * e * (1 + e))
        return -c1 * n * np.exp(-alpha * a)
    k1 = -2 * (1 - e) ** 3 / (1 + e) ** 3
    k2 = (1 - e * e) / (2 * e)
    return k1 * (1 - k2 * a) * np.exp(-alpha * a)


# ---------------------------------------------------------------- e1: moments and responses


@pytest.mark.parametrize("alpha", ALPHAS)
@pytest.mark.parametrize("taps", TAPS)
def test_fir_moments(alpha, taps):
    j = np.arange(taps) - taps // 2
    f0, d1, d2 = (fir_kernel(alpha, taps, o) for o in range(3))
    assert f0.shape == d1.shape == d2.shape == (taps,)
    assert abs(f0.sum() - 1) < 1e-14
    assert np.allclose(f0, f0[::-1], rtol=0, atol=1e-16) and np.all(f0 > 0)
    assert abs(d1.sum()) < 1e-14 and abs(np.dot(j, d1) - 1) < 1e-13
    assert abs(np.dot(j**2, d1)) < 1e-13
    assert abs(d2.sum()) < 1e-14 and abs(np.dot(j, d2)) < 1e-14
    assert abs(np.dot(j**2, d2) - 2) < 1e-12
    # responses at the centre sample: ramp -> slope, parabola -> 2c, cubic -> exact 2nd derivative
    x0 = 0.37
    t = j + x0
    assert np.dot(d1, 3.0 * t - 4.0) == pytest.approx(3.0, abs=1e-12)
    assert np.dot(d1, 1.5 * t**2) == pytest.approx(3.0 * x0, abs=1e-12)
    assert np.dot(d2, 1.5 * t**2 - t + 7) == pytest.approx(3.0, abs=1e-11)
    assert np.dot(d2, 0.5 * t**3 + 2 * t**2) == pytest.approx(3.0 * x0 + 4.0, abs=1e-11)
    assert np.dot(f0, 2 * t + 5) == pytest.approx(2 * x0 + 5, abs=1e-12)


def test_fir_table_values_match_methods():
    # docs/methods.md §a4 table (centre tap first)
    np.testing.assert_allclose(fir_kernel(0.7, 9, 0)[4:], [0.1963, 0.1657, 0.1162, 0.0745, 0.0454], atol=6e-5)
    np.testing.assert_allclose(fir_kernel(0.7, 9, 1)[5:], [0.0698, 0.0693, 0.0516, 0.0342], atol=6e-5)
    np.testing.assert_allclose(
        fir_kernel(0.1, 9, 2)[4:], [-0.0783, -0.0363, -0.0015, 0.0269, 0.0500], atol=6e-5
    )
    np.testing.assert_allclose(fir_kernel(0.7, 5, 2)[2:], [-0.6178, 0.0785, 0.2304], atol=6e-5)
    np.testing.assert_allclose(fir_kernel(0.3, 3, 1), [-0.5, 0, 0.5], atol=1e-15)
    np.testing.assert_allclose(fir_kernel(0.3, 3, 2), [1, -2, 1], atol=1e-14)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_iir_moments_interior(alpha):
    n = int(80 / alpha) * 2 + 1
    m = n // 2
    j = np.arange(n) - m
    x = np.zeros(n)
    x[m] = 1.0
    h0, h1, h2 = (iir_deriche(x, alpha, o) for o in range(3))
    # convolution form: y[n] = h(n - m); correlation moments are those of h(-j)
    d1, d2 = h1[::-1], h2[::-1]
    assert abs(h0.sum() - 1) < 1e-12
    assert abs(d1.sum()) < 1e-12 and abs(np.dot(j, d1) - 1) < 1e-11
    assert abs(np.dot(j**2, d1)) < 1e-9
    assert abs(d2.sum()) < 1e-12 and abs(np.dot(j, d2)) < 1e-11
    assert abs(np.dot(j**2, d2) - 2) < 1e-9
    # responses at the centre of long signals (far from the borders)
    t = (np.arange(n) - m) * 1.0
    assert iir_deriche(2.5 * t + 1, alpha, 1)[m] == pytest.approx(2.5, abs=1e-9)
    assert iir_deriche(0.5 * t**2 - t, alpha, 2)[m] == pytest.approx(1.0, abs=1e-8)
    assert iir_deriche(0.01 * t**3, alpha, 2)[m + 3] == pytest.approx(0.06 * 3, abs=1e-7)
    assert iir_deriche(np.full(n, -1000.0), alpha, 0)[0] == pytest.approx(-1000, abs=1e-10)
    assert abs(iir_deriche(np.full(n, -1000.0), alpha, 2)).max() < 1e-9


# ---------------------------------------------------------------- e2: IIR vs closed form and FIR


@pytest.mark.parametrize("alpha", ALPHAS)
@pytest.mark.parametrize("order", (0, 1, 2))
def test_iir_impulse_equals_closed_form(alpha, order):
    n = int(60 / alpha) * 2 + 1
    m = n // 2
    x = np.zeros(n)
    x[m] = 1.0
    h = iir_deriche(x, alpha, order)
    np.testing.assert_allclose(h, closed_form(alpha, order, np.arange(n) - m), rtol=0, atol=1e-14)


def test_iir_along_axis_and_2d():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 7))
    y = iir_deriche(x, 0.7, 1, axis=0)
    for c in range(7):
        np.testing.assert_allclose(y[:, c], iir_deriche(x[:, c], 0.7, 1), atol=1e-14)


@pytest.mark.parametrize("alpha", ALPHAS)
@pytest.mark.parametrize("order", (0, 1, 2))
def test_long_fir_equals_iir_interior(alpha, order):
    r = int(np.ceil(25 / alpha))
    rng = np.random.default_rng(2)
    x = rng.normal(size=6 * r + 1)
    y_iir = iir_deriche(x, alpha, order)
    y_fir = ndimage.correlate1d(x, fir_kernel(alpha, 2 * r + 1, order), mode="nearest")
    inner = slice(2 * r, 4 * r)
    np.testing.assert_allclose(y_fir[inner], y_iir[inner], rtol=0, atol=1e-7)
    # truncation at 12/alpha is visibly worse: the check above has teeth
    r12 = int(np.ceil(12 / alpha))
    y12 = ndimage.correlate1d(x, fir_kernel(alpha, 2 * r12 + 1, order), mode="nearest")
    assert np.abs(y12[inner] - y_iir[inner]).max() > 1e-6


# ---------------------------------------------------------------- e3: sign of the odd kernel


def test_odd_kernel_sign_on_increasing_ramp():
    ramp = np.arange(30.0) * 2.0
    assert ndimage.correlate1d(ramp, fir_kernel(0.7, 9, 1), mode="nearest")[15] == pytest.approx(2)
    assert iir_deriche(np.arange(400.0) * 2.0, 0.7, 1)[200] == pytest.approx(2)
    sp = np.array(SPACING)
    shape = (10, 12, 14)
    for axis in range(3):
        coords = np.indices(shape, dtype=float)[axis] * sp[axis]
        vol = 50.0 * coords  # increasing along one axis: +50 HU/mm
        g = volume_derivatives(vol, spacing=sp)["g"][:, 5, 6, 7]
        expect = np.zeros(3)
        expect[axis] = 50.0
        np.testing.assert_allclose(g, expect, atol=1e-10)
        gp = gradient_at(vol, [[5.0, 6.0, 7.0]], spacing=sp)[0]
        np.testing.assert_allclose(gp, expect, atol=1e-10)


# ---------------------------------------------------------------- e4: exact 3-D derivatives


def quadratic_volume(shape, spacing):
    rng = np.random.default_rng(3)
    a = 40.0
    b = rng.normal(size=3) * 30
    q = rng.normal(size=(3, 3)) * 5
    q = 0.5 * (q + q.T)  # off-diagonal terms zy, zx, yx all non-zero
    x = np.stack(np.indices(shape, dtype=float), -1) * spacing - 0.4 * np.array(shape) * spacing
    vol = a + x @ b + np.einsum("...i,ij,...j->...", x, q, x)
    g = b + 2 * x @ q
    return vol, g, 2 * q, b


@pytest.mark.parametrize("reading", ("E", "A", "B"))
@pytest.mark.parametrize("taps_z", (3, 5, None))
def test_exact_on_quadratic_anisotropic(reading, taps_z):
    sp = np.array(SPACING)
    shape = (13, 16, 17)
    vol, g, hess, b = quadratic_volume(shape, sp)
    hz, hy, hx = filter_halo(sp, taps_z=taps_z, interpolation="nearest")
    inner = (slice(hz, -hz), slice(hy, -hy), slice(hx, -hx))
    d = volume_derivatives(vol, spacing=sp, reading=reading, taps_z=taps_z)
    scale = np.abs(g).max()
    for i in range(3):
        np.testing.assert_allclose(d["g"][i][inner], g[inner][..., i], rtol=0, atol=1e-11 * scale)
    for name, (i, j) in zip(
        ("zz", "yy", "xx", "zy", "zx", "yx"), ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)), strict=True
    ):
        np.testing.assert_allclose(d[name][inner], hess[i, j], rtol=0, atol=1e-10)
    # the point path is exact at sub-voxel positions too
    rng = np.random.default_rng(4)
    lo = np.array(filter_halo(sp, taps_z=taps_z))
    pts = rng.uniform(lo, np.array(shape) - lo - 1, size=(200, 3))
    gp, hp = derivatives_at(vol, pts, spacing=sp, reading=reading, taps_z=taps_z)
    x = pts * sp - 0.4 * np.array(shape) * sp
    np.testing.assert_allclose(gp, b + x @ hess, rtol=0, atol=1e-11 * scale)
    np.testing.assert_allclose(hp, np.broadcast_to(hess, hp.shape), rtol=0, atol=1e-10)


def test_kernel_table_readings():
    sp = (1.5, 0.7, 0.7)
    a1, a2 = 0.7, 0.1
    e = kernel_table(sp, reading="E")
    assert set(e) == set(DERIVATIVES)
    np.testing.assert_array_equal(e["x"][2], fir_kernel(a1, 9, 1))
    np.testing.assert_array_equal(e["x"][1], fir_kernel(a1, 9, 0))
    np.testing.assert_array_equal(e["xx"][1], fir_kernel(a2, 9, 0))
    np.testing.assert_array_equal(e["yx"][2], fir_kernel(a2, 9, 1))
    a = kernel_table(sp, reading="A", taps_z=5)
    np.testing.assert_array_equal(a["z"][0], fir_kernel(a2, 5, 1))
    np.testing.assert_array_equal(a["zz"][2], fir_kernel(a1, 9, 0))
    b = kernel_table(sp, reading="B")
    np.testing.assert_array_equal(b["x"][1], fir_kernel(a1, 9, 0))
    np.testing.assert_array_equal(b["x"][2], fir_kernel(a2, 9, 1))
    np.testing.assert_array_equal(b["xx"][2], fir_kernel(a2, 9, 2))
    assert len(e["z"][0]) == 3  # 1.5 / 0.7 > 1.993 -> 3 taps in z


def test_choose_taps_z_rule():
    assert choose_taps_z((1.5, 0.64, 0.64)) == 3  # ratio 2.34
    assert choose_taps_z((1.5, 0.88, 0.88)) == 5  # ratio 1.70
    assert choose_taps_z((1.0, 1.0, 1.0)) == 9
    assert choose_taps_z((1.25, 1.0, 1.0)) == 7
    assert choose_taps_z((3.0, 0.5, 0.5)) == 3
    assert filter_halo((1.5, 0.7, 0.7)) == (2, 5, 5)
    assert filter_halo((1.5, 0.88, 0.88), interpolation="nearest") == (2, 4, 4)


# ---------------------------------------------------------------- point path == volume path


@pytest.fixture(scope="module")
def noisy():
    rng = np.random.default_rng(5)
    vol = rng.integers(-1024, 600, size=(11, 14, 16)).astype(np.int16)
    return vol


@pytest.mark.parametrize(
    "reading, sp, taps_z",
    [
        ("E", (1.2, 0.8, 0.75), 5),
        ("A", (1.2, 0.8, 0.75), 5),
        ("B", (1.2, 0.8, 0.75), 5),
        ("E", (1.0, 1.0, 1.0), None),
    ],
)  # 9x9x9
def test_points_equal_volume_at_voxel_centres(noisy, reading, sp, taps_z):
    d = volume_derivatives(noisy, spacing=sp, reading=reading, taps_z=taps_z)
    idx = np.argwhere(np.ones(noisy.shape, bool))  # every voxel, borders included
    for interp in ("trilinear", "nearest"):
        g, h = derivatives_at(
            noisy,
            idx.astype(float),
            spacing=sp,
            reading=reading,
            taps_z=taps_z,
            interpolation=interp,
            batch=97,
        )
        np.testing.assert_allclose(g, d["g"].reshape(3, -1).T, rtol=0, atol=1e-9)
        np.testing.assert_allclose(h[:, 0, 0], d["zz"].ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(h[:, 1, 2], d["yx"].ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(h[:, 2, 1], d["yx"].ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(h[:, 0, 2], d["zx"].ravel(), rtol=0, atol=1e-9)


@pytest.mark.parametrize("dtype", (np.int16, np.float32, np.float64))
def test_points_equal_trilinear_of_volume(noisy, dtype):
    sp = SPACING
    vol = noisy.astype(dtype)
    d = volume_derivatives(vol, spacing=sp)
    rng = np.random.default_rng(6)
    pts = rng.uniform(-0.5, np.array(vol.shape) - 0.5, size=(3000, 3))
    g, h = derivatives_at(vol, pts, spacing=sp)
    ref = np.clip(pts, 0, np.array(vol.shape) - 1).T
    for i in range(3):
        np.testing.assert_allclose(
            g[:, i], ndimage.map_coordinates(d["g"][i], ref, order=1, mode="nearest"), atol=1e-9
        )
    for name, (i, j) in zip(
        ("zz", "yy", "xx", "zy", "zx", "yx"), ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)), strict=True
    ):
        np.testing.assert_allclose(
            h[:, i, j], ndimage.map_coordinates(d[name], ref, order=1, mode="nearest"), atol=1e-9
        )
    np.testing.assert_array_equal(gradient_at(vol, pts, spacing=sp), g)
    # nearest interpolation = derivative of the rounded voxel
    gn, _ = derivatives_at(vol, pts, spacing=sp, interpolation="nearest")
    near = np.clip(np.floor(pts + 0.5).astype(int), 0, np.array(vol.shape) - 1)
    np.testing.assert_allclose(gn, d["g"][:, near[:, 0], near[:, 1], near[:, 2]].T, atol=1e-9)


def test_chunk_with_halo_equals_whole_volume(noisy):
    sp = SPACING
    hz, hy, hx = filter_halo(sp)
    z0, z1, y0, y1 = 3, 7, 5, 9
    chunk = noisy[z0 - hz : z1 + hz, y0 - hy : y1 + hy, :]
    rng = np.random.default_rng(7)
    pts = np.column_stack(
        [rng.uniform(z0, z1, 500), rng.uniform(y0, y1, 500), rng.uniform(0, noisy.shape[2] - 1, 500)]
    )
    g_all, h_all = derivatives_at(noisy, pts, spacing=sp)
    local = pts - np.array([z0 - hz, y0 - hy, 0])
    g_c, h_c = derivatives_at(chunk, local, spacing=sp)
    np.testing.assert_allclose(g_c, g_all, atol=1e-10)
    np.testing.assert_allclose(h_c, h_all, atol=1e-10)
    # one voxel less of halo breaks it
    short = noisy[z0 - hz + 1 : z1 + hz - 1, y0 - hy : y1 + hy, :]
    g_s, _ = derivatives_at(short, np.clip(local - [1, 0, 0], 0, None), spacing=sp)
    assert np.abs(g_s - g_all).max() > 1e-3


def test_empty_points(noisy):
    g, h = derivatives_at(noisy, np.zeros((0, 3)), spacing=SPACING)
    assert g.shape == (0, 3) and h.shape == (0, 3, 3)


# ---------------------------------------------------------------- bad input


def test_bad_input_raises(noisy):
    with pytest.raises(ValueError, match="taps"):
        fir_kernel(0.7, 8, 1)
    with pytest.raises(ValueError, match="alpha"):
        fir_kernel(0.0, 9, 1)
    with pytest.raises(ValueError, match="order"):
        fir_kernel(0.7, 9, 3)
    with pytest.raises(ValueError, match="order"):
        iir_deriche(np.zeros(10), 0.7, 5)
    with pytest.raises(ValueError, match="reading"):
        kernel_table(SPACING, reading="C")
    with pytest.raises(ValueError, match="spacing"):
        volume_derivatives(noisy, spacing=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="3-D"):
        volume_derivatives(noisy[0], spacing=SPACING)
    with pytest.raises(ValueError, match="outside"):
        derivatives_at(noisy, [[0.0, 0.0, 16.0]], spacing=SPACING)
    with pytest.raises(ValueError, match="NaN"):
        derivatives_at(noisy, [[0.0, np.nan, 1.0]], spacing=SPACING)
    with pytest.raises(ValueError, match="shape"):
        derivatives_at(noisy, [0.0, 1.0, 1.0], spacing=SPACING)
    with pytest.raises(ValueError, match="interpolation"):
        derivatives_at(noisy, [[1.0, 1.0, 1.0]], spacing=SPACING, interpolation="cubic")


def test_the_run_modules_do_not_import_scipy_signal():
    # scipy.signal takes about 0.6 s to import and only the reference iir_deriche needs it:
    # the command's preloaded modules (and the mesh stage's gradient) must not pull it in
    import subprocess
    import sys

    code = (
        "import sys; from ctc_cad.workflows.schedulers import preload_run_modules; "
        "preload_run_modules(); import ctc_cad.tasks.deriche; print('scipy.signal' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
