"""The crest ball of the ``adaptive`` estimators (tasks/adaptive.py, docs/curvature.md).

On a fold crest whose patch is narrower than the mesh's coarse sampling across it (a 2-3 mm
fold on 1-2 mm slices), the shape operator is the normal-cycle curvature measure in a 1.5 mm
ball. Checked against an independent numpy form of the measure (Cohen-Steiner & Morvan: the
signed dihedral angles times the edge lengths inside the ball, over the area of the faces whose
centroid is inside), against the phantoms' truth, and for what must not change: finely sampled
crests, every other shape, the vertex numbering, the chunks and the PSF correction.
"""

import numpy as np
import pytest
from bench_modules import load_benchmark
from chunk_helpers import chunked_estimate

from ctc_cad.tasks import adaptive as A
from ctc_cad.tasks.methods import parse_estimator
from ctc_cad.tasks.neighbourhood import mesh_adjacency, prepare_graph, pseudo_geodesic_neighbourhood
from ctc_cad.tasks.pipeline import estimate

pa = load_benchmark("phantom_accuracy")

THICK = (1.5, 0.85, 0.85)  # a common clinical grid: 1.5 mm slices, 0.85 mm pixels


def _case(name, grid, noise=pa.NOISE_HU):
    ph = pa.make_phantom(name, grid, noise)
    surf, seeds, truth = pa.surface_and_targets(ph)
    return ph, surf, seeds, truth


@pytest.fixture(scope="module")
def fold2_thick():
    return _case("fold2", THICK)


def _adaptive(surf, seeds, **kw):
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    ip, ix = mesh_adjacency(f, len(v))
    return A.adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, **kw)


def _reference_H(v, f, normals, pts, ball):
    """The normal-cycle H in a ball, numpy, edge by edge (lumen convention: the faces turned
    to their corners' normals; an edge whose far face drops below the near one's plane bends
    away from the lumen and counts negative)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = 0.5 * np.linalg.norm(fn, axis=1)
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    fn *= np.where(np.einsum("ij,ij->i", fn, normals[f].sum(axis=1)) >= 0, 1.0, -1.0)[:, None]
    faces_of = {}
    for k, tri in enumerate(f):
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            faces_of.setdefault((min(a, b), max(a, b)), []).append(k)
    edges = [(e, fs) for e, fs in faces_of.items() if len(fs) == 2]
    cent = v[f].mean(axis=1)
    out = []
    for p in pts:
        total = 0.0
        for (a, b), (fa, fb) in edges:
            o, d = v[a], v[b] - v[a]
            ll, lo, oo = d @ d, d @ (o - p), (o - p) @ (o - p)
            disc = lo * lo - ll * (oo - ball * ball)
            if disc <= 0:
                continue
            t1 = np.clip((-lo - np.sqrt(disc)) / ll, 0, 1)
            t2 = np.clip((-lo + np.sqrt(disc)) / ll, 0, 1)
            beta = np.arccos(np.clip(fn[fa] @ fn[fb], -1, 1))
            opp = int(f[fb].sum() - a - b)
            total += (t2 - t1) * np.sqrt(ll) * (-beta if (v[opp] - v[a]) @ fn[fa] < 0 else beta)
        inside = np.einsum("ij,ij->i", cent - p, cent - p) <= ball * ball
        out.append(total / (2.0 * area[inside].sum()))
    return np.array(out)


def test_kernel_equals_the_numpy_measure(fold2_thick):
    _, surf, seeds, _ = fold2_thick
    v, n = surf["verts"], surf["normals"]
    f = np.ascontiguousarray(surf["faces"], dtype=np.int64)
    ip, ix = mesh_adjacency(f, len(v))
    graph = prepare_graph(v, ip, ix)
    some = seeds[:: max(1, len(seeds) // 12)]
    nb = pseudo_geodesic_neighbourhood(v, None, None, 5.0, seeds=some, graph=graph)
    S = A._crest_ball(v, n, f, A._vertex_faces(f, len(v)), graph, nb, np.arange(len(some)), 1.5)
    # the reference on the faces near the seeds only (the measure is local; this keeps it quick)
    near = np.flatnonzero(
        np.min(np.linalg.norm(v[f].mean(axis=1)[:, None] - v[some][None], axis=2), axis=1) < 4
    )
    ref = _reference_H(v, f[near], n, v[some], 1.5)
    np.testing.assert_allclose(0.5 * (S[:, 0] + S[:, 2]), ref, rtol=1e-10, atol=1e-12)
    # a crest along x: the principal direction across it carries the curvature, along it ~0
    k1, k2, _, _ = A._principal(S[:, 0], S[:, 1], S[:, 2])
    assert np.all(k2 < -0.7) and np.all(np.abs(k1) < 0.25)


def test_faces_take_their_side_from_the_winding_where_the_ct_normals_lie_in_the_surface():
    """A 1.5 mm fold on 2 mm slices: the CT normals of 592 faces lie nearly in the surface, on
    its wrong side (the derivative filter sees both sides of the fold). Those faces take their
    side from the winding, so the crest reads as a crest (H < 0); turned by their CT normals
    alone, its ball rows read a median H of +0.24 mm^-1."""
    _, surf, _, _ = _case("fold1.5", (2.0, 0.85, 0.85))
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.sum(np.einsum("ij,ij->i", fn, n[f].sum(axis=1)) < 0) > 100  # the case is what it says
    ip, ix = mesh_adjacency(f, len(v))
    # (no floor on the crest width: every reading of the ball is kept, whatever its H)
    every = (1.3, 1.1, 1.5, 1e3)
    terms = A.adaptive_blur_terms(v, n, ip, ix, faces=f, crest_ball=every)
    ball = terms["as_measured"] > 0
    assert ball.sum() > 50
    assert np.median(0.5 * (terms["sop_a"] + terms["sop_c"])[ball]) < 0
    # every CT normal reversed: the other side is the lumen, H changes sign exactly
    flipped = A.adaptive_blur_terms(v, -n, ip, ix, faces=f, crest_ball=every)
    np.testing.assert_array_equal(flipped["as_measured"], terms["as_measured"])
    np.testing.assert_allclose(flipped["sop_a"][ball], -terms["sop_a"][ball], rtol=1e-12, atol=1e-14)


def test_thin_fold_on_thick_slices_reads_its_crest(fold2_thick):
    """The 2 mm fold (crest radius 1 mm, H = -0.5 mm^-1) on 1.5 x 0.85 x 0.85 mm: one row of
    vertices on the crest, which the normal fits read 40 % flat; the ball within 6 %."""
    _, surf, seeds, truth = fold2_thick
    new = _adaptive(surf, seeds)
    old = _adaptive(surf, seeds, crest_ball=None)
    err_new = np.median(np.abs(new["H"] - truth["H"]))
    err_old = np.median(np.abs(old["H"] - truth["H"]))
    assert err_new < 0.04 and err_old > 0.15
    assert np.all(np.isfinite(new["H"])) and np.all(new["H"] < 0)
    # a fold crest is still never polyp-shaped: one principal curvature near 0
    assert np.median(np.abs(new["k1"])) < 0.1


@pytest.mark.parametrize("name", ["fold", "fold2", "fold3"])
def test_crest_ball_on_the_1_5_mm_slices_of_the_accuracy_study(name):
    """1.5 x 0.7 x 0.7 mm, 20 HU: the crests of 2-3 mm folds, against the fits alone."""
    _, surf, seeds, truth = _case(name, "aniso")
    new = np.median(np.abs(_adaptive(surf, seeds)["H"] - truth["H"]))
    old = np.median(np.abs(_adaptive(surf, seeds, crest_ball=None)["H"] - truth["H"]))
    assert new < {"fold": 0.015, "fold2": 0.032, "fold3": 0.015}[name]
    if name != "fold":  # (the 2.5 mm fold's fit is as good there: 0.008 against 0.012)
        assert old > 1.4 * new


def test_finely_sampled_crests_and_other_shapes_are_unchanged():
    # the 0.7 mm grid samples the crests finely (longest edges about 1.05 mm): the fit stays
    for name, grid in (("fold", "iso"), ("fold2", "iso"), ("sphere2.5", "aniso"), ("cap4.5", "aniso")):
        _, surf, seeds, _ = _case(name, grid)
        a, b = _adaptive(surf, seeds), _adaptive(surf, seeds, crest_ball=None)
        np.testing.assert_array_equal(a["H"], b["H"])
        np.testing.assert_array_equal(a["k1"], b["k1"])


def test_crest_ball_numbering_invariance(fold2_thick):
    _, surf, seeds, _ = fold2_thick
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(v))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(v))
    f2 = inv[f][rng.permutation(len(f))]
    f2 = np.roll(f2, 1, axis=1)  # rotated corners: the same winding
    a = _adaptive(surf, seeds)
    surf2 = {"verts": v[perm], "normals": n[perm], "faces": f2}
    b = _adaptive(surf2, inv[seeds])
    assert np.max(np.abs(a["H"] - b["H"]) / np.abs(a["H"])) <= 1e-9
    assert np.max(np.abs(a["k2"] - b["k2"]) / np.abs(a["k2"])) <= 1e-9


def test_crest_ball_in_chunks_equals_the_whole_mesh(fold2_thick):
    _, surf, _, _ = fold2_thick
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    for name in ("adaptive", "adaptive-psf"):
        est = parse_estimator(name)
        opts = {"psf_sigma_mm": 0.7} if name == "adaptive-psf" else {}
        whole = estimate(v, n, f, est, **opts)
        for shared in (False, True):
            parts = chunked_estimate(v, n, f, est, n_chunks=4, shared_cells=shared, **opts)
            np.testing.assert_allclose(parts["H"], whole["H"], rtol=1e-10, atol=1e-12)


def test_psf_correction_leaves_the_crest_ball_as_measured(fold2_thick):
    ph, surf, seeds, _ = fold2_thick
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    ip, ix = mesh_adjacency(f, len(v))
    terms = A.adaptive_blur_terms(v, n, ip, ix, seeds=seeds, faces=f)
    ball = terms["as_measured"] > 0
    assert ball.mean() > 0.5  # most of this crest is measured by the ball
    plain = _adaptive(surf, seeds)
    psf = A.corrected_curvature(terms, 0.7)
    np.testing.assert_array_equal(psf["H"][ball], plain["H"][ball])
    # ...and the correction itself is still applied elsewhere on the mesh
    rest = np.setdiff1d(np.arange(len(v)), seeds)[::50]
    t2 = A.adaptive_blur_terms(v, n, ip, ix, seeds=rest, faces=f)
    assert not np.array_equal(A.corrected_curvature(t2, 0.7)["H"], A.corrected_curvature(t2, 0.0)["H"])


def test_crest_ball_changes_no_other_vertex(fold2_thick):
    """adaptive-psf's correction fits the Hessian of the fits' H, so outside the ball's own
    vertices every value is the fits-only estimator's, bit for bit."""
    _, surf, _, _ = fold2_thick
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    ip, ix = mesh_adjacency(f, len(v))
    with_ball = A.adaptive_blur_terms(v, n, ip, ix, faces=f)
    fits = A.adaptive_blur_terms(v, n, ip, ix, faces=f, crest_ball=None)
    ball = with_ball["as_measured"] > 0
    assert 50 < ball.sum() < 0.2 * len(v)
    a, b = A.corrected_curvature(with_ball, 0.7), A.corrected_curvature(fits, 0.7)
    for k in ("H", "k1", "k2"):
        np.testing.assert_array_equal(a[k][~ball], b[k][~ball])
    assert not np.allclose(a["H"][ball], b["H"][ball])


def test_crest_ball_parameters_are_checked(fold2_thick):
    _, surf, seeds, _ = fold2_thick
    for bad in ((1.3, 1.1), (0.0, 1.1, 1.5), (1.3, 1.1, 3.0), (1.3, -1.0, 1.5)):
        with pytest.raises(ValueError, match="crest_ball"):
            _adaptive(surf, seeds[:3], crest_ball=bad)
