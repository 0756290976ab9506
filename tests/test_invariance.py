"""Curvature must not depend on how the mesh is numbered (issue 10).

Every estimator is run on a mesh and on the same mesh with its vertices relabelled at random,
its faces shuffled and each face's corners rotated (same orientation). H must agree to 1e-9
relative at every vertex: the neighbourhoods and fits see only geometry.
"""

import numpy as np
import pytest
from bench_modules import load_benchmark
from skimage.measure import marching_cubes

from ctc_cad.tasks.methods import DEFAULT_METHODS, PATCH_MODELS, parse_estimator
from ctc_cad.tasks.pipeline import estimate, prepare_surface
from ctc_cad.tasks.surface import mesh_vertex_normals

MESH_ESTIMATORS = (
    *PATCH_MODELS,
    "spline@3",
    "two-stage",
    "two-stage-spline",
    "two-stage@4/2",
    "normal-fit@3",
    "adaptive@6",
    "adaptive",  # the default's uncorrected form
    "adaptive-psf",
)
DEFAULTS = tuple(DEFAULT_METHODS.split(","))


def _relabelled(verts, normals, faces, seed):
    """The same mesh numbered differently: new vertex i is old vertex perm[i]."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(verts))
    inv = np.argsort(perm)
    f2 = inv[faces][rng.permutation(len(faces))]
    f2 = np.roll(f2, rng.integers(1, 3), axis=1)  # rotate the corners: same winding
    return verts[perm], normals[perm], f2, perm, inv


@pytest.fixture(scope="module")
def ball():
    """Marching-cubes ball, R = 8 mm at 0.7 mm, centre off the grid; mesh normals."""
    h = 0.7
    g = np.arange(-11.0, 11.01, h)
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    r = np.sqrt((Z - 0.13) ** 2 + (Y + 0.21) ** 2 + (X - 0.07) ** 2)
    v, f, _, _ = marching_cubes(r, 8.0, spacing=(h,) * 3)
    v = v.astype(np.float64) + g[0]
    return v, mesh_vertex_normals(v, f), f


@pytest.fixture(scope="module")
def ct_tube():
    """CT-like air tube (R = 6 mm, 1.5 x 0.7 x 0.7 mm, 20 HU noise) through prepare_surface."""
    pa = load_benchmark("phantom_accuracy")
    ph = pa.tube(pa.GRIDS["aniso"], R=6.0, length=24.0)
    surf = prepare_surface(ph.hu, spacing=ph.spacing, origin=ph.origin)
    return ph, surf


def _check(a, b, name):
    assert a.shape == b.shape
    both = np.isfinite(a) & np.isfinite(b)
    np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b), err_msg=name)
    assert both.mean() > 0.9, name
    rel = np.abs(a[both] - b[both]) / np.maximum(np.abs(a[both]), 1e-12)
    assert rel.max() <= 1e-9, f"{name}: max relative change {rel.max():.3g}"


def test_the_default_is_the_blur_corrected_adaptive_estimator():
    """The paper's kernel and two-stage beside the project's own estimator with the PSF
    correction (docs/curvature.md, "The default: adaptive-psf"); plain adaptive by name."""
    assert DEFAULTS == ("kernel", "two-stage", "adaptive-psf")
    est = parse_estimator(DEFAULTS[-1])
    assert est.kind == "adaptive" and est.psf
    assert not parse_estimator("adaptive").psf


@pytest.mark.parametrize(
    "method", tuple(dict.fromkeys(MESH_ESTIMATORS + tuple(m for m in DEFAULTS if m != "kernel")))
)
def test_ball_numbering_invariance(ball, method):
    v, n, f = ball
    v2, n2, f2, perm, inv = _relabelled(v, n, f, seed=3)
    # no volume here to measure the blur from: a fixed sigma for adaptive-psf
    kw = {"psf_sigma_mm": 0.7} if parse_estimator(method).psf else {}
    a = estimate(v, n, f, method, **kw)["H"]
    b = estimate(v2, n2, f2, method, **kw)["H"][inv]
    _check(a, b, method)


@pytest.mark.parametrize("method", tuple(dict.fromkeys(MESH_ESTIMATORS + DEFAULTS)))
def test_ct_tube_numbering_invariance(ct_tube, method):
    ph, surf = ct_tube
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    v2, n2, f2, perm, inv = _relabelled(v, n, f, seed=5)
    kw = {"volume": surf["clean"], "spacing": ph.spacing, "origin": ph.origin}
    seeds = np.random.default_rng(0).choice(len(v), min(len(v), 3000), replace=False)
    a = estimate(v, n, f, method, seeds=seeds, **kw)["H"]
    b = estimate(v2, n2, f2, method, seeds=inv[seeds], **kw)["H"]
    _check(a, b, method)


@pytest.mark.parametrize("axis", [0, 2])
def test_default_agrees_on_an_axis_flipped_volume(ct_tube, axis):
    """The mirrored volume meshes to mirrored vertices with a different triangulation."""
    from scipy.spatial import cKDTree

    ph, surf = ct_tube
    hu2 = np.ascontiguousarray(np.flip(ph.hu, axis=axis))
    surf2 = prepare_surface(hu2, spacing=ph.spacing, origin=ph.origin)
    # position in the original frame of each flipped-volume vertex
    lo = ph.origin[axis]
    hi = ph.origin[axis] + (ph.hu.shape[axis] - 1) * ph.spacing[axis]
    back = surf2["verts"].copy()
    back[:, axis] = lo + hi - back[:, axis]
    dist, match = cKDTree(surf["verts"]).query(back)
    assert np.median(dist) < 1e-6 and np.mean(dist < 1e-6) > 0.99
    f2 = surf2["faces"]
    # a different triangulation: some faces of the mirror image are not faces of the original
    assert {tuple(sorted(t)) for t in match[f2].tolist()} != {
        tuple(sorted(t)) for t in surf["faces"].tolist()
    }
    # score the tube's wall (H = 1/(2R)), not its flat end caps where H = 0
    q = surf["verts"] - load_benchmark("phantom_accuracy").OFFSET
    wall = (np.abs(np.hypot(q[:, 0], q[:, 2]) - 6.0) < 1.0) & (np.abs(q[:, 1]) < 8.0)
    kw = {"spacing": ph.spacing, "origin": ph.origin}
    for method in dict.fromkeys([*DEFAULTS, "adaptive"]):
        est = parse_estimator(method)
        if est.kind == "kernel":
            continue
        # adaptive-psf measures the blur sigma on each copy from its own volume
        a = estimate(surf, method, volume=surf["clean"], **kw)["H"]
        b = estimate(surf2, method, volume=surf2["clean"], **kw)["H"]
        ok = (dist < 1e-6) & wall[match]
        assert ok.sum() > 500
        rel = np.abs(a[match[ok]] - b[ok]) / np.abs(a[match[ok]])
        print(method, axis, np.median(rel))
        if est.kind == "adaptive":
            assert np.median(rel) <= 0.01  # measured 0.28-0.68 %
