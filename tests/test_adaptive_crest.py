"""The crest patch of the ``adaptive`` estimator (tasks/adaptive.py, docs/curvature.md).

Where the first pass reads a ridge (|k|max >= 0.5 mm^-1, |k|min <= 0.25 |k|max: a fold crest),
the second-pass patch is stretched along the crest, where the curvature hardly varies. Truth:
a tissue rod of radius R seen from the air (k1 = 0, k2 = -1/R, H = -1/(2R)); a ball, which is
never a ridge, is left exactly as before.
"""

import numpy as np
import pytest
from chunk_helpers import chunked_estimate
from skimage.measure import marching_cubes

from ctc_cad.tasks.adaptive import adaptive_curvature
from ctc_cad.tasks.methods import parse_estimator
from ctc_cad.tasks.neighbourhood import mesh_adjacency
from ctc_cad.tasks.pipeline import estimate

H_VOX = 0.7
C = np.array([0.13, -0.21, 0.07])
R_ROD = 1.5


def _mesh(field, lo, hi):
    g = [np.arange(a, b + 1e-9, H_VOX) for a, b in zip(lo, hi, strict=True)]
    Z, Y, X = np.meshgrid(*g, indexing="ij")
    v, f, _, _ = marching_cubes(field(Z, Y, X), 0.0, spacing=(H_VOX,) * 3)
    return v.astype(np.float64) + np.array([a[0] for a in g]), f.astype(np.int64)


def _tilted(n, deg, seed):
    """Unit normals tilted by about ``deg`` degrees at random (a CT normal's noise)."""
    rng = np.random.default_rng(seed)
    m = n + np.radians(deg) * rng.normal(size=n.shape)
    return m / np.linalg.norm(m, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def rod():
    """Tissue rod of radius 1.5 mm along y; normals out of the rod (into the air)."""
    v, f = _mesh(lambda Z, Y, X: np.hypot(Z - C[0], X - C[2]) - R_ROD, [-4, -12, -4], [4, 12, 4])
    q = v - C
    n = np.stack([q[:, 0], np.zeros(len(v)), q[:, 2]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    body = np.flatnonzero(np.abs(q[:, 1]) < 5.0)  # far from the open ends
    return v, f, n, body


def _run(v, f, n, seeds, faces=True, **kw):
    ip, ix = mesh_adjacency(f, len(v))
    return adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f if faces else None, **kw)


def test_crest_patch_reads_a_rod_and_averages_its_noise(rod):
    v, f, n, body = rod
    truth = -1.0 / (2 * R_ROD)
    # the noisy normals alone (faces=None): what the longer axis averages is their noise
    noisy = _tilted(n, 4.0, seed=1)
    new = _run(v, f, noisy, body, faces=False)
    old = _run(v, f, noisy, body, faces=False, crest=None)
    assert np.median(np.abs(new["H"] / truth - 1)) < 0.03  # measured 1.6 % (round patch: 7.3 %)
    assert np.std(new["H"] / truth) < 0.5 * np.std(old["H"] / truth)  # measured 0.25x
    assert np.median(np.abs(new["k1"])) < 0.05 / R_ROD
    # with the mesh normals and exact CT normals it stays on the truth
    exact = _run(v, f, n, body)
    assert not np.allclose(exact["H"], _run(v, f, n, body, crest=None)["H"])  # the rule applies
    assert np.median(np.abs(exact["H"] / truth - 1)) < 0.035  # measured 2.8 % (round: 2.5 %)


def test_ball_is_never_a_crest():
    """A 2 mm ball: |k| = 0.5 mm^-1 reaches k_crest, but it is umbilic, not a ridge."""
    R = 2.0
    v, f = _mesh(
        lambda Z, Y, X: np.sqrt((Z - C[0]) ** 2 + (Y - C[1]) ** 2 + (X - C[2]) ** 2) - R, [-4] * 3, [4] * 3
    )
    n = (v - C) / np.linalg.norm(v - C, axis=1, keepdims=True)
    n = _tilted(n, 2.0, seed=2)
    a = _run(v, f, n, None)
    b = _run(v, f, n, None, crest=None)
    np.testing.assert_array_equal(a["H"], b["H"])
    assert np.median(np.abs(a["H"] * R + 1)) < 0.1


def test_rod_numbering_invariance(rod):
    v, f, n, body = rod
    n = _tilted(n, 3.0, seed=4)
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(v))
    inv = np.argsort(perm)
    f2 = np.roll(inv[f][rng.permutation(len(f))], 1, axis=1)
    a = _run(v, f, n, body)["H"]
    b = _run(v[perm], f2, n[perm], inv[body])["H"]
    assert np.all(np.isfinite(a))
    assert np.max(np.abs(a - b) / np.abs(a)) <= 1e-9


@pytest.mark.parametrize("method", ["adaptive", "adaptive-psf"])
def test_rod_chunked_equals_unchunked(rod, method):
    v, f, n, _ = rod
    n = _tilted(n, 3.0, seed=5)
    est = parse_estimator(method)
    kw = {"psf_sigma_mm": 0.6} if est.psf else {}
    whole = estimate(v, n, f, est, **kw)
    merged = chunked_estimate(v, n, f, est, n_chunks=5, **kw)
    for key in ("k1", "k2", "H", "K"):
        np.testing.assert_allclose(merged[key], whole[key], rtol=1e-10, atol=1e-12, equal_nan=True)


def test_bad_crest_parameter(rod):
    v, f, n, body = rod
    with pytest.raises(ValueError, match="crest"):
        _run(v, f, n, body, crest=(0.5, 1.5))
    with pytest.raises(ValueError, match="crest"):
        _run(v, f, n, body, crest=(0.5, 0.25, 2.0))
