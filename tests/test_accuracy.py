"""Fast pins of the phantom accuracy study (benchmarks/phantom_accuracy.py, docs/curvature.md).

Only claims the full run confirms are asserted, on its smallest cases: CT-like phantoms at
0.7 x 0.7 x 1.5 mm with 20 HU noise, through the project's prepare_surface / estimate.
"""

import numpy as np
import pytest
from bench_modules import load_benchmark
from scipy import ndimage

from ctc_cad.tasks.patch import FLAG_FALLBACK
from ctc_cad.tasks.pipeline import estimate

pa = load_benchmark("phantom_accuracy")


def _run(ph, methods):
    surf, seeds, truth = pa.surface_and_targets(ph)
    out = {}
    for m in methods:
        est = estimate(
            surf["verts"],
            surf["normals"],
            surf["faces"],
            m,
            seeds=seeds,
            volume=surf["clean"],
            spacing=ph.spacing,
            origin=ph.origin,
        )
        out[m] = (est, pa.score(est, truth, iso_H=ph.iso_H))
    return surf, seeds, truth, out


@pytest.fixture(scope="module")
def sphere5():
    return _run(
        pa.make_phantom("sphere5", "aniso", pa.NOISE_HU), ("kernel", "spline", "two-stage", "adaptive")
    )


@pytest.fixture(scope="module")
def fold():
    return _run(pa.make_phantom("fold", "aniso", pa.NOISE_HU), ("kernel", "two-stage", "adaptive"))


# ---- the truth machinery ------------------------------------------------------------------------


def test_blurred_ball_matches_numerical_blur():
    # closed form vs a finely sampled ball indicator through gaussian_filter
    h, R = 0.1, 2.5
    g = np.arange(-5.0, 5.0 + h / 2, h)
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    r = np.sqrt(Z**2 + Y**2 + X**2)
    num = ndimage.gaussian_filter(np.clip(0.5 + (R - r) / h, 0, 1), pa.PSF_MM / h)
    c = len(g) // 2
    ref = pa._blurred_ball(r[c, c, c:], R)
    assert np.max(np.abs(num[c, c, c:] - ref)) < 5e-3
    assert pa._blurred_ball(np.array([R]), R)[0] < 0.5  # the level set shrinks on a ball


def test_ellipsoid_truth_at_the_axis_tips():
    a = np.array([6.0, 4.0, 3.0])
    q = np.array([[7.0, 0, 0], [0, 3.5, 0], [0, 0, 2.0]])
    p = pa.ellipsoid_closest(q, a)
    np.testing.assert_allclose(p, np.diag(a), atol=1e-9)
    k1, k2 = pa.implicit_curvature(-2 * p / a**2, np.broadcast_to(np.diag(-2 / a**2), (3, 3, 3)))
    # tissue inside, lumen convention: at the tip of axis i the curvatures are -a_i / a_j^2
    np.testing.assert_allclose(k1, [-6 / 16, -4 / 36, -3 / 36], rtol=1e-9)
    np.testing.assert_allclose(k2, [-6 / 9, -4 / 9, -3 / 16], rtol=1e-9)


def test_ellipsoid_closest_is_orthogonal_projection():
    rng = np.random.default_rng(1)
    a = np.array([6.0, 4.0, 3.0])
    q = rng.normal(size=(200, 3)) * a
    p = pa.ellipsoid_closest(q, a)
    np.testing.assert_allclose(np.sum((p / a) ** 2, axis=1), 1.0, atol=1e-9)
    n = p / a**2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = q - p
    tangential = d - np.sum(d * n, axis=1, keepdims=True) * n
    assert np.max(np.linalg.norm(tangential, axis=1)) < 1e-8


def test_torus_truth():
    ph = pa.torus((3.0, 3.0, 3.0), noise=0.0)  # coarse: only the truth function is used
    c, R, r = pa.OFFSET, pa.TORUS_R, pa.TORUS_r
    v = c + np.array([[0.0, R + r, 0.0], [0.0, R - r, 0.0], [r, R, 0.0]])
    t = ph.truth(v)
    np.testing.assert_allclose(t["k1"], [1 / r, 1 / r, 1 / r])
    np.testing.assert_allclose(t["k2"], [1 / (R + r), -1 / (R - r), 0.0], atol=1e-15)
    assert np.all(t["H"] > 0) and np.all(t["dist"] < 1e-12)


# ---- accuracy claims ----------------------------------------------------------------------------


def test_sphere5_sign_and_kernel_accuracy(sphere5):
    _, seeds, truth, out = sphere5
    assert len(seeds) > 400
    assert np.median(truth["dist"]) < 0.2  # mesh vertices near the true sphere
    for m in ("kernel", "two-stage"):
        assert out[m][1]["sign_ok"] >= 0.99
        assert out[m][1]["nan_frac"] == 0.0
    assert out["kernel"][1]["med_rel_H"] <= 0.08  # full run: 5.4-5.6 %


def test_sphere5_two_stage_misses_the_5_percent_target_by_model_bias(sphere5):
    # full run: +22 to +24 % on every grid and noise level. r1 = 5 mm = R: no stage 2 (the fit
    # error stays below tau), so two-stage is the 5 mm bicubic, biased toward larger |H|.
    _, _, _, out = sphere5
    ts, sp = out["two-stage"][0], out["spline"][0]
    np.testing.assert_array_equal(ts["H"], sp["H"])
    assert 0.15 <= out["two-stage"][1]["bias_rel_H"] <= 0.30
    assert out["two-stage"][1]["polyp_like"] >= 0.95  # still inside the candidate window


def test_sphere5_adaptive_meets_3_percent(sphere5):
    _, _, _, out = sphere5
    s = out["adaptive"][1]
    assert s["med_rel_H"] <= 0.03  # full run: 1.9 % (aniso, 20 HU)
    assert s["nan_frac"] == 0.0 and s["sign_ok"] == 1.0 and s["polyp_like"] >= 0.99


def test_sphere2_5_adaptive_reads_the_level_set():
    """Why the 8 % target on the 2.5 mm ball is out of reach of any mesh-faithful estimator:
    the -480 HU level set of the blurred ball (PSF 0.7 mm), which marching cubes meshes, is
    itself 9 % more curved than the ball. adaptive reads that level set within 3 % (full run:
    1.1-2.1 %), so its error against the ball is the level set's (full run: 8.0-10.3 %)."""
    ph = pa.make_phantom("sphere2.5", "aniso", pa.NOISE_HU)
    assert 0.085 < ph.iso_H / -0.4 - 1.0 < 0.095  # exact: r_iso = 2.2924 mm
    _, _, _, out = _run(ph, ("adaptive",))
    s = out["adaptive"][1]
    assert s["med_rel_H_iso"] <= 0.03
    assert s["nan_frac"] == 0.0 and s["polyp_like"] == 1.0
    assert s["bias_rel_H"] > 0.05  # too curved, as the level set is


def test_cap_adaptive_accuracy():
    # a polyp cap on the wall: the adaptive radius stays on the cap (full run: 3.0 %)
    ph = pa.make_phantom("cap6", "aniso", pa.NOISE_HU)
    _, seeds, truth, out = _run(ph, ("adaptive", "two-stage"))
    np.testing.assert_allclose(truth["H"], -1 / 6.0)
    assert out["adaptive"][1]["med_rel_H"] <= 0.03  # full run: 1.2 %
    assert out["two-stage"][1]["med_rel_H"] > 2 * out["adaptive"][1]["med_rel_H"]


def test_tube_two_stage_error_and_sign():
    ph = pa.make_phantom("tube", "aniso", pa.NOISE_HU)
    _, _, _, out = _run(ph, ("kernel", "two-stage", "adaptive"))
    assert out["adaptive"][1]["med_rel_H"] <= 0.03  # full run: 2.2 %
    assert out["adaptive"][1]["sign_ok"] >= 0.99
    s = out["two-stage"][1]
    assert s["sign_ok"] >= 0.99
    assert s["med_rel_H"] <= 0.08  # full run: 6.6 % (aniso, 20 HU), 3.4 % (iso, 20 HU)
    # the kernel reads the 15 mm air tube much worse (full run: 27-35 %)
    assert out["kernel"][1]["med_rel_H"] > 2 * s["med_rel_H"]
    assert out["kernel"][1]["sign_ok"] >= 0.99


def test_fold_crest_is_never_polyp_like(fold):
    _, seeds, truth, out = fold
    assert len(seeds) > 50
    np.testing.assert_allclose(truth["k2"], -1 / pa.FOLD_RHO)
    for m in ("kernel", "two-stage", "adaptive"):
        assert out[m][1]["polyp_like"] == 0.0
        assert out[m][1]["nan_frac"] == 0.0
        assert out[m][1]["ridge_like"] == 1.0
    # adaptive reads the crest within 0.03 mm^-1 (full run: 0.013-0.03; trimesh 0.004-0.03)
    assert out["adaptive"][1]["med_dH"] < 0.03
    # two-stage: the 3 mm stage-2 patch wraps over the crest (graph test); the smaller
    # fallback patches (stage 3) give a value instead of NaN (68 % NaN before)
    est = out["two-stage"][0]
    assert np.mean(est["stage"] == 3) > 0.5
    assert np.all((est["flag"][est["stage"] == 3] & FLAG_FALLBACK) != 0)


# ---- peers ------------------------------------------------------------------------------------


def test_peers_oriented_to_the_lumen_convention(sphere5):
    pytest.importorskip("igl")
    pytest.importorskip("trimesh")
    pytest.importorskip("vtk")
    pytest.importorskip("rtree")
    peers = load_benchmark("peers")
    surf, seeds, truth, _ = sphere5
    from ctc_cad.tasks.surface import mesh_vertex_normals

    v, f = surf["verts"], surf["faces"]
    sign = np.sign(np.sum(mesh_vertex_normals(v, f) * surf["normals"], axis=1))[seeds]
    results = {
        "igl": {k: x[seeds] for k, x in peers.igl_curvature(v, f, radius=5).items()},
        "trimesh": peers.trimesh_curvature(v, f, seeds, radius=3.0),
        "vtk": {k: x[seeds] for k, x in peers.vtk_curvature(v, f).items()},
    }
    for name, res in results.items():
        lum = peers.to_lumen(res, sign)
        # a polyp has H = -1/R from the lumen (a wrong orientation would give +1/R)
        assert 0.6 < np.median(lum["H"]) / truth["H"][0] < 1.4, name
        assert np.mean(lum["H"] < 0) >= 0.9, name  # VTK's noisy 1-ring H: 94 % here
        assert np.all(lum["k1"] >= lum["k2"])


def test_thin_fold_crest_uses_the_mesh_normals_on_a_fine_grid():
    """The 2 mm fold on the 0.7 mm grid: the CT normals, smoothed by the derivative filter
    across the thin fold, read the crest about 13 % flat; the thin-crest rule hands such
    crests to the mesh normals where the mesh samples them finely (full run: median |dH|
    0.026 mm^-1 against 0.068 without the rule, 0.014 with the crest patch too; trimesh's
    best 0.054)."""
    from ctc_cad.tasks.adaptive import adaptive_curvature
    from ctc_cad.tasks.neighbourhood import mesh_adjacency

    ph = pa.make_phantom("fold2", "iso", pa.NOISE_HU)
    surf, seeds, truth = pa.surface_and_targets(ph)
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    ip, ix = mesh_adjacency(f, len(v))
    scores = {
        thin: pa.score(adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, **kw), truth)
        for thin, kw in (("rule", {}), ("none", {"thin": None}))
    }
    assert scores["rule"]["med_dH"] < 0.035
    assert scores["none"]["med_dH"] > 1.8 * scores["rule"]["med_dH"]
    assert scores["rule"]["polyp_like"] == 0.0 and scores["rule"]["nan_frac"] == 0.0
    # on 1.5 mm slices (longest edges 1.2 mm) the rule stays out: the CT normals are kept
    ph = pa.make_phantom("fold2", "aniso", pa.NOISE_HU)
    surf, seeds, truth = pa.surface_and_targets(ph)
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    ip, ix = mesh_adjacency(f, len(v))
    a = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f)
    b = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, thin=None)
    assert np.median(np.abs(a["H"] - b["H"])) < 1e-12


def test_crest_patch_on_the_fold_across_1_5_mm_slices(fold):
    """The 2.5 mm fold on 1.5 mm slices, 20 HU: the crest patch (an ellipse stretched along the
    ridge) averages the noise along the crest (docs/curvature.md, "Fold crests on 1.5 mm
    slices": 0.0078 mm^-1 against 0.0127 with round patches; trimesh's best 0.0122). The
    default measures most of this crest with the crest ball instead (tests/test_crest_ball.py);
    the patch is what it falls back on."""
    from ctc_cad.tasks.adaptive import adaptive_curvature
    from ctc_cad.tasks.neighbourhood import mesh_adjacency

    surf, seeds, truth, out = fold
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    ip, ix = mesh_adjacency(f, len(v))
    patch = pa.score(adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, crest_ball=None), truth)
    round_ = pa.score(
        adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, crest=None, crest_ball=None), truth
    )
    assert patch["med_dH"] < 0.010
    assert round_["med_dH"] > 1.3 * patch["med_dH"]
    assert patch["nan_frac"] == 0 and patch["polyp_like"] == 0
