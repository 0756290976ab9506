"""Patch curvature (tasks/patch.py): docs/methods.md sections c, d and checks e7-e9."""

import warnings

import numpy as np
import pytest
from scipy import interpolate
from skimage.measure import marching_cubes

from ctc_cad.tasks.adaptive import oriented_mesh_normals
from ctc_cad.tasks.neighbourhood import (
    Neighbourhoods,
    mesh_adjacency,
    pseudo_geodesic_neighbourhood,
)
from ctc_cad.tasks.patch import (
    FLAG_FALLBACK,
    FLAG_FIT_ERROR,
    FLAG_GRAPH,
    FLAG_ILL_CONDITIONED,
    FLAG_NAN,
    FLAG_TOO_FEW,
    MODEL_CODES,
    fit_patches,
    local_frames,
    principal_curvatures_from_derivatives,
    two_stage_curvature,
)

MODELS = ("spline", "quadratic", "paraboloid")


def _cross(a, b):
    # geometric cross product of (z, y, x) vectors
    return -np.cross(a, b)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def single_patch(x, y, z, normal, origin=(0.0, 0.0, 0.0)):
    """Vertices p + x e1 + y e2 + z n (in local_frames' frame of n), seed first, one nbhd."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    e1, e2 = local_frames(n[None])
    x, y, z = (np.concatenate([[0.0], np.asarray(a, float)]) for a in (x, y, z))
    verts = np.asarray(origin) + x[:, None] * e1 + y[:, None] * e2 + z[:, None] * n
    normals = np.repeat(n[None], len(verts), axis=0)
    dist = np.linalg.norm(verts - verts[0], axis=1)
    nb = Neighbourhoods(np.array([0, len(verts)]), np.arange(len(verts)), dist, np.array([0]))
    return verts, normals, nb


def disc_sample(rng, m, radius=3.0):
    rho = radius * np.sqrt(rng.uniform(0.05, 1.0, m))
    phi = rng.uniform(0, 2 * np.pi, m)
    return rho * np.cos(phi), rho * np.sin(phi)


def sphere_mesh(R=10.0, h=1.0):
    """Marching cubes of the implicit sphere R - |x| at voxel size h, centred at 0."""
    n = int(np.ceil(R / h)) + 3
    g = np.arange(-n, n + 1) * h
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    verts, faces, _, _ = marching_cubes(R - np.sqrt(X**2 + Y**2 + Z**2), 0.0, spacing=(h, h, h))
    verts = verts + g[0]
    return verts, faces


@pytest.fixture(scope="module")
def sphere():
    verts, faces = sphere_mesh()
    indptr, indices = mesh_adjacency(faces, len(verts))
    normals = verts / np.linalg.norm(verts, axis=1, keepdims=True)  # outward = into the "air"
    return verts, faces, normals, indptr, indices


# ------------------------------------------------------------------ curvature from derivatives


def test_derivative_formulas_saddle_and_hemisphere():
    k1, k2, H, K = principal_curvatures_from_derivatives(0, 0, 2, 0, -2)
    assert (H, K, k1, k2) == (0, -4, 2, -2)
    # upper hemisphere z = sqrt(R^2 - x^2 - y^2) off-centre: normal (-fx,-fy,1)/W is outward
    R, x, y = 4.0, 1.3, -2.1
    z = np.sqrt(R**2 - x**2 - y**2)
    fx, fy = -x / z, -y / z
    fxx, fyy, fxy = -(R**2 - y**2) / z**3, -(R**2 - x**2) / z**3, -x * y / z**3
    k1, k2, H, K = principal_curvatures_from_derivatives(fx, fy, fxx, fxy, fyy)
    np.testing.assert_allclose([k1, k2, H, K], [-1 / R, -1 / R, -1 / R, 1 / R**2], rtol=1e-10, atol=1e-7)


def test_local_frames_orthonormal_right_handed():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(50, 3))
    n[:3] = np.eye(3)
    e1, e2 = local_frames(n)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    for a, b in ((e1, e2), (e1, n), (e2, n)):
        np.testing.assert_allclose(np.sum(a * b, axis=1), 0, atol=1e-14)
    for a in (e1, e2):
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1, rtol=1e-14)
    np.testing.assert_allclose(_cross(e1, e2), n, atol=1e-14)
    with pytest.raises(ValueError, match="normals"):
        local_frames(np.zeros((2, 3)))


def test_local_frames_bitwise_the_cross_product_formula():
    """The compiled frames are bitwise the documented formula's, written with numpy: e1 the
    normalised cross of the least aligned axis (the first of equal components) with n, e2 = n
    x e1; normals with tied and zero components, unnormalised, and non-finite ones."""
    rng = np.random.default_rng(7)
    n = np.concatenate(
        [
            rng.normal(size=(2000, 3)) * rng.uniform(1e-3, 1e3, size=(2000, 1)),
            rng.integers(-2, 3, size=(2000, 3)).astype(float),  # many ties, many zeros
        ]
    )
    n = n[np.any(n != 0, axis=1)]
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    axis = np.zeros_like(unit)
    axis[np.arange(len(unit)), np.argmin(np.abs(unit), axis=1)] = 1.0
    want1 = _cross(axis, unit)
    want1 /= np.linalg.norm(want1, axis=1, keepdims=True)
    want2 = _cross(unit, want1)
    e1, e2 = local_frames(n)
    # bit patterns, so that a zero's sign counts too
    np.testing.assert_array_equal(e1.view(np.int64), want1.view(np.int64))
    np.testing.assert_array_equal(e2.view(np.int64), want2.view(np.int64))
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError, match="non-finite"):
            local_frames(np.array([[1.0, 0.0, 0.0], [bad, 1.0, 0.0]]))


# ------------------------------------------------------------------ exact fits (e7)


def _poly(model, rng):
    """Random polynomial in the model's space (zero at the origin) and its derivatives at 0."""
    if model == "spline":
        c = rng.normal(size=(4, 4)) * 0.05
        c[0, 0] = 0.0
        f = lambda x, y: sum(c[i, j] * x**i * y**j for i in range(4) for j in range(4))  # noqa
        d = (c[1, 0], c[0, 1], 2 * c[2, 0], c[1, 1], 2 * c[0, 2])
    else:
        a, b, cc, dd, e = rng.normal(size=5) * 0.1
        if model == "paraboloid":
            dd = e = 0.0
        f = lambda x, y: a * x**2 + b * x * y + cc * y**2 + dd * x + e * y  # noqa
        d = (dd, e, 2 * a, b, 2 * cc)
    return f, d


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("model", MODELS)
def test_exact_on_model_space_in_tilted_frame(model, backend):
    rng = np.random.default_rng(7)
    for _ in range(5):
        f, d = _poly(model, rng)
        x, y = disc_sample(rng, 40)
        verts, normals, nb = single_patch(x, y, f(x, y), rng.normal(size=3), origin=rng.normal(size=3) * 20)
        r = fit_patches(verts, normals, nb, model=model, backend=backend)
        got = [r[k][0] for k in ("fx", "fy", "fxx", "fxy", "fyy")]
        np.testing.assert_allclose(got, d, atol=1e-10)
        assert r["fit_error"][0] < 1e-12
        assert r["flag"][0] == 0 and r["model_used"][0] == MODEL_CODES[model]
        want = principal_curvatures_from_derivatives(*d)
        np.testing.assert_allclose([r[k][0] for k in ("k1", "k2", "H", "K")], want, atol=1e-10)


def test_quadratic_5_and_6_terms_match_lstsq_reference():
    rng = np.random.default_rng(3)
    x, y = disc_sample(rng, 40)
    z = 0.3 + 0.1 * x + 0.2 * x**2 - 0.1 * y**3 + 0.05 * rng.normal(size=x.shape)
    verts, normals, nb = single_patch(x, y, z, rng.normal(size=3))
    X, Y, Z = (np.concatenate([[0.0], a]) for a in (x, y, z))  # the seed is a sample
    cols = [X, Y, X**2, X * Y, Y**2]
    for const in (False, True):
        A = np.stack(([np.ones_like(X)] if const else []) + cols, axis=1)
        c = np.linalg.lstsq(A, Z, rcond=None)[0][int(const) :]
        r = fit_patches(verts, normals, nb, model="quadratic", constant_term=const)
        got = [r[k][0] for k in ("fx", "fy", "fxx", "fxy", "fyy")]
        np.testing.assert_allclose(got, [c[0], c[1], 2 * c[2], c[3], 2 * c[4]], atol=1e-10)
        e = np.sqrt(np.mean((Z - A @ np.linalg.lstsq(A, Z, rcond=None)[0]) ** 2))
        rmax = np.max(nb.distance)  # default r of the fit error: the farthest sample
        np.testing.assert_allclose(r["fit_error"][0], e / rmax, rtol=1e-10)
    # a cubic term is outside the quadratic's space: not exact (the test can fail)
    verts, normals, nb = single_patch(x, y, 0.1 * x**2 + 0.05 * x**3, [0, 0, 1])
    assert fit_patches(verts, normals, nb, model="quadratic")["fit_error"][0] > 1e-4
    assert fit_patches(verts, normals, nb, model="spline")["fit_error"][0] < 1e-12


@pytest.mark.parametrize("model", MODELS)
def test_saddle_and_elliptic_paraboloid(model):
    rng = np.random.default_rng(11)
    x, y = disc_sample(rng, 60)
    for _ in range(3):
        n = rng.normal(size=3)
        # saddle in an arbitrary in-plane orientation: rotate (x, y) by phi
        phi = rng.uniform(0, np.pi)
        xr, yr = np.cos(phi) * x + np.sin(phi) * y, -np.sin(phi) * x + np.cos(phi) * y
        r = fit_patches(*single_patch(x, y, xr**2 - yr**2, n), model=model)
        np.testing.assert_allclose([r["H"][0], r["K"][0]], [0, -4], atol=1e-9)
        R1, R2 = 4.0, 9.0
        r = fit_patches(*single_patch(x, y, xr**2 / (2 * R1) + yr**2 / (2 * R2), n), model=model)
        np.testing.assert_allclose([r["k1"][0], r["k2"][0]], [1 / R1, 1 / R2], atol=1e-10)


@pytest.mark.parametrize("model", MODELS)
def test_rotation_invariance(model):
    rng = np.random.default_rng(5)
    x, y = disc_sample(rng, 50)
    if model == "spline":
        # the tensor-bicubic space is not closed under in-plane rotation, so invariance holds on
        # total-degree-3 data (closed under rotation), not on arbitrary samples
        z = 0.1 * x**2 - 0.05 * x * y + 0.2 * y**2 + 0.01 * x**3 - 0.02 * x * y**2 + 0.03 * y**3
    else:
        z = 0.1 * x**2 + 0.3 * y**2 + 0.02 * x**3 + 0.001 * rng.normal(size=x.shape)
    verts, normals, nb = single_patch(x, y, z, [1, 0, 0])
    ref = fit_patches(verts, normals, nb, model=model)
    for _ in range(5):
        Q = random_rotation(rng)
        r = fit_patches(verts @ Q.T + rng.normal(size=3), normals @ Q.T, nb, model=model)
        for k in ("H", "K", "k1", "k2", "fit_error"):
            np.testing.assert_allclose(r[k], ref[k], rtol=1e-10, atol=1e-12)


# ------------------------------------------------------------------ FITPACK route equivalence (e8)


def _fitpack_derivatives(x, y, z):
    bbox = [x.min(), x.max(), y.min(), y.max()]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lsq = interpolate.LSQBivariateSpline(x, y, z, [], [], bbox=bbox, kx=3, ky=3)
        smooth = interpolate.SmoothBivariateSpline(x, y, z, bbox=bbox, kx=3, ky=3, s=1e12)
        tx, ty = [bbox[0]] * 4 + [bbox[1]] * 4, [bbox[2]] * 4 + [bbox[3]] * 4
        tck, fp, ier, msg = interpolate.bisplrep(
            x,
            y,
            z,
            task=-1,
            tx=tx,
            ty=ty,
            kx=3,
            ky=3,
            xb=bbox[0],
            xe=bbox[1],
            yb=bbox[2],
            ye=bbox[3],
            full_output=1,
        )
    assert ier <= 0, msg
    assert len(smooth.get_knots()[0]) == 8 and len(smooth.get_knots()[1]) == 8
    orders = [(1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    out = []
    for ev in (
        lambda i, j: lsq.ev(0, 0, dx=i, dy=j),
        lambda i, j: smooth.ev(0, 0, dx=i, dy=j),
        lambda i, j: interpolate.bisplev(0, 0, tck, dx=i, dy=j),
    ):
        out.append([float(ev(i, j)) for i, j in orders])
    return np.array(out), lsq.get_residual()


def test_bicubic_equals_fitpack_on_sphere_mesh(sphere):
    verts, _, normals, indptr, indices = sphere
    rng = np.random.default_rng(2)
    seeds = rng.choice(len(verts), 12, replace=False)
    noisy = verts + rng.normal(scale=0.05, size=verts.shape)  # keep the residual non-zero
    nb = pseudo_geodesic_neighbourhood(noisy, indptr, indices, 5.0, seeds=seeds)
    res = fit_patches(noisy, normals, nb, model="spline", radius_mm=5.0)
    e1, e2 = local_frames(normals[seeds])
    for k, s in enumerate(seeds):
        q, _ = nb.neighbours(k)
        rel = noisy[q] - noisy[s]
        x, y, z = rel @ e1[k], rel @ e2[k], rel @ normals[s]
        ref, fp = _fitpack_derivatives(x, y, z)
        got = [res[name][k] for name in ("fx", "fy", "fxx", "fxy", "fyy")]
        for row in ref:
            np.testing.assert_allclose(got, row, atol=1e-8)
        np.testing.assert_allclose(res["fit_error"][k] * 5.0, np.sqrt(fp / len(q)), rtol=1e-6)


def test_fitpack_rejects_what_we_flag():
    # FITPACK needs >= 16 points; a point outside bbox is only a warning (promoted here)
    rng = np.random.default_rng(4)
    x, y = disc_sample(rng, 12)
    with pytest.raises(Exception):  # noqa: B017 - FITPACK's error type differs across scipy versions
        interpolate.LSQBivariateSpline(x, y, x * y, [], [], kx=3, ky=3)
    x, y = disc_sample(rng, 30)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(UserWarning):
            interpolate.LSQBivariateSpline(x, y, x * y, [], [], bbox=[-1, 1, -1, 1], kx=3, ky=3)


# ------------------------------------------------------------------ failure modes (e9)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_too_few_samples_fall_back_and_flag(backend):
    rng = np.random.default_rng(8)
    x, y = disc_sample(rng, 9)  # 10 samples with the seed: < 16
    r = fit_patches(*single_patch(x, y, 0.1 * x**2 + 0.2 * y**2, [0, 1, 0]), model="spline", backend=backend)
    assert r["flag"][0] == FLAG_TOO_FEW and r["model_used"][0] == MODEL_CODES["quadratic"]
    np.testing.assert_allclose([r["k1"][0], r["k2"][0]], [0.4, 0.2], atol=1e-10)
    x, y = disc_sample(rng, 1)
    r = fit_patches(*single_patch(x, y, x, [0, 1, 0]), model="spline", backend=backend)
    assert r["flag"][0] & FLAG_NAN and r["flag"][0] & FLAG_TOO_FEW
    assert r["model_used"][0] == 0 and np.isnan(r["H"][0]) and np.isnan(r["fit_error"][0])


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_degenerate_neighbourhoods_are_flagged(backend):
    rng = np.random.default_rng(9)
    # three distinct y rows: no tensor cubic in y, but a quadratic is determined
    x = np.tile(np.linspace(-2, 2, 10), 3)
    y = np.repeat([-1.0, 0.5, 1.5], 10)
    r = fit_patches(
        *single_patch(x, y, 0.1 * x**2 - 0.3 * y**2 + 0.2 * x * y, [1, 1, 1]), model="spline", backend=backend
    )
    assert r["flag"][0] == FLAG_ILL_CONDITIONED
    assert r["model_used"][0] == MODEL_CODES["quadratic"]
    np.testing.assert_allclose(r["K"][0], 4 * 0.1 * -0.3 - 0.2**2, atol=1e-10)
    # collinear: every model is singular -> NaN, flagged
    x = rng.uniform(-3, 3, 30)
    r = fit_patches(*single_patch(x, 0 * x, 0.1 * x**2, [0, 0, 1]), model="spline", backend=backend)
    assert r["flag"][0] & FLAG_NAN and r["flag"][0] & FLAG_ILL_CONDITIONED
    assert np.isnan(r["k1"][0]) and r["model_used"][0] == 0


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_gate_threshold_is_lambda_ratio_of_scaled_normal_matrix(backend):
    rng = np.random.default_rng(14)
    x, y = disc_sample(rng, 25)
    X, Y = np.concatenate([[0.0], x]), np.concatenate([[0.0], y])
    h = np.max(np.abs(np.concatenate([X, Y])))
    A = np.stack([(X / h) ** i * (Y / h) ** j for i in range(4) for j in range(4)], axis=1)
    ev = np.linalg.eigvalsh(A.T @ A)
    ratio = ev[0] / ev[-1]
    patch = single_patch(x, y, 0.1 * x**2 + 0.2 * y**2, [0, 1, 1])
    above = fit_patches(*patch, model="spline", rcond=ratio * 1.001, backend=backend)
    below = fit_patches(*patch, model="spline", rcond=ratio * 0.999, backend=backend)
    assert above["flag"][0] == FLAG_ILL_CONDITIONED
    assert above["model_used"][0] == MODEL_CODES["quadratic"]
    assert below["flag"][0] == 0 and below["model_used"][0] == MODEL_CODES["spline"]


def test_graph_test_flag():
    rng = np.random.default_rng(10)
    x, y = disc_sample(rng, 30)
    verts, normals, nb = single_patch(x, y, 0.1 * x**2, [0, 0, 1])
    assert fit_patches(verts, normals, nb)["flag"][0] == 0
    normals[5] = -normals[5]
    r = fit_patches(verts, normals, nb)
    assert r["flag"][0] == FLAG_GRAPH and np.isfinite(r["H"][0])


def test_bad_input():
    rng = np.random.default_rng(0)
    x, y = disc_sample(rng, 20)
    verts, normals, nb = single_patch(x, y, x * y, [0, 0, 1])
    with pytest.raises(ValueError, match="model"):
        fit_patches(verts, normals, nb, model="cubic")
    with pytest.raises(ValueError, match="normals"):
        fit_patches(verts, normals[:-1], nb)
    with pytest.raises(ValueError, match="seeds"):
        fit_patches(verts, normals, nb, seeds=[3])
    with pytest.raises(ValueError, match="max_samples"):
        fit_patches(verts, normals, nb, max_samples=0)
    with pytest.raises(ValueError, match="verts"):
        fit_patches(verts[:, :2], normals, nb)


# ------------------------------------------------------------------ mesh-level behaviour


def test_backends_agree_and_max_samples_is_bfs_prefix(sphere):
    verts, _, normals, indptr, indices = sphere
    rng = np.random.default_rng(12)
    noisy = verts + rng.normal(scale=0.1, size=verts.shape)
    seeds = rng.choice(len(verts), 300, replace=False)
    nb = pseudo_geodesic_neighbourhood(noisy, indptr, indices, 5.0, seeds=seeds)
    for model in MODELS:
        a = fit_patches(noisy, normals, nb, model=model)
        b = fit_patches(noisy, normals, nb, model=model, backend="numpy")
        for k in ("k1", "k2", "H", "K", "fit_error"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-12)
        for k in ("flag", "model_used", "n_samples"):
            np.testing.assert_array_equal(a[k], b[k])
    a = fit_patches(noisy, normals, nb, max_samples=30)
    b = fit_patches(noisy, normals, nb.truncate(30))
    assert np.all(a["n_samples"] == np.minimum(nb.sizes, 30))
    for k in ("H", "K", "fit_error"):
        np.testing.assert_array_equal(a[k], b[k])
    sub = fit_patches(noisy, normals, nb, seeds=seeds[::-7])
    np.testing.assert_array_equal(sub["seeds"], seeds[::-7])
    full = fit_patches(noisy, normals, nb)
    np.testing.assert_array_equal(sub["H"], full["H"][::-7])


def test_sphere_mesh_sign_and_accuracy(sphere):
    verts, _, normals, indptr, indices = sphere
    seeds = np.arange(0, len(verts), 5)
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 4.0, seeds=seeds)
    for model in MODELS:
        r = fit_patches(verts, normals, nb, model=model)
        # normals point out of the ball = into the air: a polyp-like cap, H = -1/R
        assert np.all(r["H"] < 0) and np.all(r["K"] > 0)
        assert abs(np.mean(r["H"]) * -10.0 - 1) < 0.06
        assert np.all(r["flag"] == 0)


def test_two_stage_switches_exactly_where_error_exceeds_tau(sphere):
    verts, faces, normals, indptr, indices = sphere
    rng = np.random.default_rng(13)
    noisy = verts.copy()
    rough = verts[:, 0] > 3.0  # one rough cap: large stage-1 errors there
    noisy[rough] += rng.normal(scale=0.4, size=(rough.sum(), 3))
    seeds = np.arange(0, len(verts), 3)
    nb1 = pseudo_geodesic_neighbourhood(noisy, indptr, indices, 5.0, seeds=seeds)
    s1 = fit_patches(noisy, normals, nb1, model="spline", radius_mm=5.0)
    tau = float(np.median(s1["fit_error"]))
    out = two_stage_curvature(noisy, normals, indptr, indices, r1=5.0, r2=3.0, tau=tau, seeds=seeds)
    two = s1["fit_error"] > tau
    assert 0.3 < two.mean() < 0.7
    np.testing.assert_array_equal(out["stage"] == 1, ~two)
    np.testing.assert_array_equal(out["fit_error_stage1"], s1["fit_error"])
    np.testing.assert_array_equal(out["H"][~two], s1["H"][~two])
    nb2 = pseudo_geodesic_neighbourhood(noisy, indptr, indices, 3.0, seeds=seeds[two])
    s2 = fit_patches(noisy, normals, nb2, model="quadratic", radius_mm=3.0)
    ok2 = s2["fit_error"] <= tau
    assert 0 < ok2.sum() < len(ok2)
    # stage 2 is used as fitted: a large stage-2 error is flagged, not discarded
    good2 = (s2["flag"] & (FLAG_GRAPH | FLAG_NAN)) == 0
    np.testing.assert_array_equal(out["H"][two][good2], s2["H"][good2])
    np.testing.assert_array_equal(out["fit_error"][two][good2], s2["fit_error"][good2])
    np.testing.assert_array_equal(out["stage"][two], np.where(good2, 2, 3))
    f = out["flag"][two]
    g = good2 & ok2
    assert not np.any(f[g] & (FLAG_FIT_ERROR | FLAG_NAN | FLAG_FALLBACK))
    assert np.all((f[good2 & ~ok2] & FLAG_FIT_ERROR) != 0)
    # where stage 2 is not a graph, a smaller quadratic patch (stage 3) or NaN, never silently
    fb = ~good2
    assert np.all((f[fb] & (FLAG_FALLBACK | FLAG_NAN)) != 0)
    np.testing.assert_array_equal(np.isnan(out["H"][two][fb]), (f[fb] & FLAG_NAN) != 0)
    blocked = two_stage_curvature(
        noisy, normals, indptr, indices, r1=5.0, r2=3.0, tau=tau, seeds=seeds, block_size=37
    )
    for k in out:
        np.testing.assert_array_equal(blocked[k], out[k])
    with pytest.raises(ValueError, match="second"):
        two_stage_curvature(noisy, normals, indptr, indices, second="paraboloid")


# ------------------------------------------------------------------ paper Figs. 4 and 5 findings


def _sphere_error(res, R=10.0):
    """Mean over vertices of the relative error of |k| (both principal curvatures)."""
    return float(np.mean(np.abs(np.abs(np.stack([res["k1"], res["k2"]])) * R - 1)))


@pytest.fixture(scope="module")
def sphere_nbhd(sphere):
    verts, faces, normals, indptr, indices = sphere
    seeds = np.arange(0, len(verts), 3)
    nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 5.0, seeds=seeds)
    return nb, oriented_mesh_normals(verts, faces, normals)


def test_fig4_sample_size_findings(sphere, sphere_nbhd):
    verts, _, normals, _, _ = sphere
    nb, mesh_n = sphere_nbhd
    err = {
        (model, m): _sphere_error(fit_patches(verts, mesh_n, nb, model=model, max_samples=m))
        for model in MODELS
        for m in (16, 18, 30, 60)
    }
    # the paraboloid performs worst (with estimated normals, ~2 degrees off here)
    for m in (16, 30, 60):
        assert err["paraboloid", m] > 2 * err["quadratic", m]
    for m in (30, 60):
        assert err["paraboloid", m] > 2 * err["spline", m]
    # the spline is as accurate as the quadratic except at small samples
    for m in (16, 18):
        assert err["spline", m] > 3 * err["quadratic", m]
    for m in (30, 60):
        assert abs(err["spline", m] - err["quadratic", m]) < 0.01


def test_fig5_normal_error_findings(sphere, sphere_nbhd):
    verts, _, normals, _, _ = sphere
    nb, _ = sphere_nbhd
    rng = np.random.default_rng(0)
    t = rng.normal(size=(len(nb), 3))
    n0 = normals[nb.seeds]
    t -= np.sum(t * n0, axis=1, keepdims=True) * n0
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    err = {}
    for ang in (0, 10, 20, 30, 40, 50):
        a = np.deg2rad(ang)
        sn = np.cos(a) * n0 + np.sin(a) * t
        for model in MODELS:
            err[model, ang] = _sphere_error(fit_patches(verts, normals, nb, model=model, seed_normals=sn))
    # the paraboloid performs worst: it has no linear terms to absorb the tilt
    for ang in (10, 20, 30, 40, 50):
        assert err["paraboloid", ang] > 3 * max(err["quadratic", ang], err["spline", ang])
    # the quadratic's error grows past 20 degrees, and faster and faster
    q = [err["quadratic", a] for a in (20, 30, 40, 50)]
    assert np.all(np.diff(q) > 0) and np.all(np.diff(np.diff(q)) > 0) and q[-1] > 3 * q[0]
    # NOT confirmed: the paper's spline stays accurate to 50 degrees; here its error grows too
    # and is larger than the quadratic's at every tilt (docs/curvature.md, Figures 4 and 5)
    for ang in (20, 30, 40, 50):
        assert err["spline", ang] > err["quadratic", ang]
    assert err["spline", 50] > 0.15
