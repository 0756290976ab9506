"""Patch curvature: least-squares Monge patches on mesh neighbourhoods, and the two-stage method.

At each seed vertex ``p`` with unit normal ``n`` (into the lumen) the neighbours are expressed in
a local frame ``(e1, e2, n)`` and a height function ``z = f(x, y)`` is fitted by least squares.
Curvatures follow from the derivatives of ``f`` at the origin (Huang, Summers & Hara 2005,
Eqs. 7-10). Because ``+z`` is the lumen normal, the results are in the lumen convention: a polyp
apex ``z = -(x^2 + y^2) / (2R)`` has ``H = -1/R``.

Models (scaled monomials ``u = x/h``, ``v = y/h``, ``h`` = max |x|, |y| of the sample):

``"spline"``
    the 16 tensor monomials ``u^i v^j``, ``0 <= i, j <= 3``. This is exactly the space of
    FITPACK's bicubic spline with no interior knots (``LSQBivariateSpline(..., tx=[], ty=[])``),
    so the least-squares solution is the same function (docs/methods.md §c3).
``"quadratic"``
    the paper's Eq. 13, ``a x^2 + b xy + c y^2 + d x + e y`` (5 terms through the origin);
    ``constant_term=True`` adds the constant of the 6-term variant of docs/methods.md §c3.
``"paraboloid"``
    Eq. 12, ``a x^2 + b xy + c y^2`` (3 terms through the origin).

Degeneracy gate: a model is rejected when the sample has fewer points than coefficients or when
``lambda_min / lambda_max`` of its normal matrix is below ``RCOND``; the fit then falls back
spline -> quadratic -> paraboloid -> NaN, and the ``flag`` bit field says why. Nothing is
dropped silently.

References
----------
A. Huang, R. M. Summers, A. K. Hara, "Surface curvature estimation for automatic colonic polyp
detection", Proc. SPIE 5746, Medical Imaging 2005, doi:10.1117/12.594644.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import validate

__all__ = [
    "FLAG_TOO_FEW",
    "FLAG_ILL_CONDITIONED",
    "FLAG_GRAPH",
    "FLAG_NAN",
    "FLAG_FIT_ERROR",
    "FLAG_FALLBACK",
    "FALLBACK_RADII",
    "MODEL_CODES",
    "RCOND",
    "TAU",
    "fit_patches",
    "local_frames",
    "principal_curvatures_from_derivatives",
    "two_stage_curvature",
]

# flag bits (uint8)
FLAG_TOO_FEW = 1  # fewer samples than coefficients for a model that was tried
FLAG_ILL_CONDITIONED = 2  # the degeneracy gate rejected a model that was tried
FLAG_GRAPH = 4  # some neighbour normal has n_i . n <= 0: the patch is not a graph over the frame
FLAG_NAN = 8  # no model could be fitted, or the result is not finite: curvatures are NaN
FLAG_FIT_ERROR = 16  # two-stage only: the last stage tried still had fit error > tau
FLAG_FALLBACK = 32  # two-stage only: stage 2 was not a graph; a smaller quadratic patch was used

# Two-stage fallback radii (mm), tried in turn where the stage-2 patch fails the graph test or
# cannot be fitted (a 3 mm patch wraps over a 2-2.5 mm fold crest, whose normal turns by 180
# degrees over 3.1-3.9 mm of arc). The paper's method ends at stage 2; NaN there was ours.
FALLBACK_RADII = (2.0, 1.5, 1.0)

# model codes reported in ``model_used``; 0 = none
MODEL_CODES = {"paraboloid": 1, "quadratic": 2, "spline": 3}

# lambda_min / lambda_max threshold of the scaled normal matrix (docs/methods.md §c4, inferred)
RCOND = 1e-10

# Two-stage threshold on eps = e_rms / r1 of the stage-1 bicubic. Calibrated on a paper-scale
# synthetic cohort that is not the evaluation data (6 patients, seed 1; the evaluation cohort is
# seed 0): among tau in 0.004..0.1 and no refit, of those reaching the best sensitivity at N = 9
# (10/10 polyps), the one with the fewest false positives per dataset at the largest N keeping it.
# benchmarks/calibrate_tau.py, docs/calibration.md. Stage-1 eps medians there: wall 0.009,
# polyps 0.015, folds 0.048, stool 0.029.
TAU = 0.02

_MODELS = ("spline", "quadratic", "paraboloid")


def _exponents(model, constant_term):
    if model == "spline":
        return [(i, j) for i in range(4) for j in range(4)]
    if model == "quadratic":
        e = [(2, 0), (1, 1), (0, 2), (1, 0), (0, 1)]
        return [(0, 0)] + e if constant_term else e
    return [(2, 0), (1, 1), (0, 2)]


def _chain(model):
    return _MODELS[_MODELS.index(model) :]


def principal_curvatures_from_derivatives(fx, fy, fxx, fxy, fyy):
    """Principal, mean and Gaussian curvature of the graph ``z = f(x, y)`` at a point.

    Paper Eqs. 7-10 with the normal ``(-fx, -fy, 1) / W``: curvature is positive where the
    surface bends toward ``+z``.

    Parameters
    ----------
    fx, fy, fxx, fxy, fyy : array_like, broadcastable
        First and second partial derivatives of ``f``.

    Returns
    -------
    k1, k2, H, K : ndarray
        ``k1 >= k2``; ``H = (k1 + k2) / 2``, ``K = k1 k2``. ``H^2 - K`` is clipped at 0.

    Examples
    --------
    >>> k1, k2, H, K = principal_curvatures_from_derivatives(0.0, 0.0, 2.0, 0.0, -2.0)
    >>> float(H), float(K), float(k1), float(k2)
    (0.0, -4.0, 2.0, -2.0)
    """
    fx, fy, fxx, fxy, fyy = (np.asarray(a, dtype=np.float64) for a in (fx, fy, fxx, fxy, fyy))
    w2 = 1.0 + fx * fx + fy * fy
    K = (fxx * fyy - fxy * fxy) / (w2 * w2)
    H = ((1.0 + fy * fy) * fxx - 2.0 * fx * fy * fxy + (1.0 + fx * fx) * fyy) / (2.0 * w2**1.5)
    d = np.sqrt(np.maximum(H * H - K, 0.0))
    return H + d, H - d, H, K


def local_frames(normals):
    """Tangent frames ``(e1, e2)`` orthonormal to each normal (docs/methods.md §c1).

    ``e1 = normalise(a x n)`` with ``a`` the coordinate axis least aligned with ``n``, and
    ``e2 = n x e1``, so ``(e1, e2, n)`` is a right-handed orthonormal frame in physical space.

    Parameters
    ----------
    normals : (N, 3) array
        Normals in (z, y, x) order; they need not be unit length but must be non-zero.

    Returns
    -------
    e1, e2 : (N, 3) ndarray
        Unit tangent vectors in (z, y, x) order.
    """
    n = validate.points3(normals, name="normals", rows="N")
    e1, e2 = np.empty_like(n), np.empty_like(n)
    if not _frames_kernel(np.ascontiguousarray(n), e1, e2):
        raise ValueError("normals contain zero or non-finite vectors")
    return e1, e2


@njit(cache=True, nogil=True)
def _frames_kernel(n, e1, e2):
    # local_frames row by row, the numpy version's arithmetic in its order (norms as
    # ((x0^2 + x1^2) + x2^2), the cross with a unit axis as -np.cross would compute it), so
    # the frames are bitwise those of the vectorised code, 17 times faster; False on a zero
    # or non-finite normal
    for i in range(n.shape[0]):
        m = np.sqrt((n[i, 0] * n[i, 0] + n[i, 1] * n[i, 1]) + n[i, 2] * n[i, 2])
        if not (np.isfinite(m) and m != 0.0):
            return False
        z, y, x = n[i, 0] / m, n[i, 1] / m, n[i, 2] / m
        # the axis least aligned with n (the first of equals, as argmin)
        k = 1 if abs(y) < abs(z) else 0
        if abs(x) < min(abs(z), abs(y)):
            k = 2
        a0, a1, a2 = (1.0 if k == 0 else 0.0), (1.0 if k == 1 else 0.0), (1.0 if k == 2 else 0.0)
        # -cross(a, n) and -cross(n, e1), each component as numpy's cross: p*q - r*s, negated
        # (the geometric cross product: storing (z, y, x) reverses numpy's handedness)
        c0 = -(a1 * x - a2 * y)
        c1 = -(a2 * z - a0 * x)
        c2 = -(a0 * y - a1 * z)
        r = np.sqrt((c0 * c0 + c1 * c1) + c2 * c2)
        c0, c1, c2 = c0 / r, c1 / r, c2 / r
        e1[i, 0], e1[i, 1], e1[i, 2] = c0, c1, c2
        e2[i, 0] = -(y * c2 - x * c1)
        e2[i, 1] = -(x * c0 - z * c2)
        e2[i, 2] = -(z * c1 - y * c0)
    return True


# --------------------------------------------------------------------------------------------
# numba kernel: one seed at a time, normal equations + Cholesky (16 x 16 at most)


@njit(cache=True, nogil=True)
def _cholesky_inplace(G, nc):
    for j in range(nc):
        s = G[j, j]
        for k in range(j):
            s -= G[j, k] * G[j, k]
        if not (s > 0.0):
            return False
        d = np.sqrt(s)
        G[j, j] = d
        for i in range(j + 1, nc):
            t = G[i, j]
            for k in range(j):
                t -= G[i, k] * G[j, k]
            G[i, j] = t / d
    return True


# ~200 lines: one numba kernel, the per-seed loop nest (frame, design matrix, Cholesky, model
# fallback chain) the JIT compiles as one function; split, it would pass scratch arrays per seed
@njit(cache=True, nogil=True)
def _fit_kernel(
    verts,
    normals,
    frame_n,
    frame_e1,
    frame_e2,
    seed_ids,
    indptr,
    indices,
    distance,
    max_m,
    radius,
    exps,
    ncoefs,
    codes,
    rcond,
    d_out,
    err_out,
    m_out,
    flag_out,
    model_out,
):
    n_seeds = seed_ids.shape[0]
    mmax = 0
    for i in range(n_seeds):
        c = min(indptr[i + 1] - indptr[i], max_m)
        if c > mmax:
            mmax = c
    us = np.empty(mmax)
    vs = np.empty(mmax)
    zs = np.empty(mmax)
    pu = np.empty(7)
    pv = np.empty(7)
    # every normal-matrix entry is a moment sum(u^p v^q), p, q <= 6: 49 sums per sample
    # instead of 136 products, shared by all fallback levels
    M = np.empty((7, 7))
    Bz = np.empty((4, 4))
    G = np.empty((16, 16))
    G0 = np.empty((16, 16))
    Linv = np.empty((16, 16))
    b = np.empty(16)
    coef = np.empty(16)
    n_levels = ncoefs.shape[0]
    for i in range(n_seeds):
        s = seed_ids[i]
        start = indptr[i]
        cnt = min(indptr[i + 1] - start, max_m)
        m_out[i] = cnt
        flag = 0
        for q in range(5):
            d_out[i, q] = np.nan
        err_out[i] = np.nan
        model_out[i] = 0
        n0, n1, n2 = frame_n[i, 0], frame_n[i, 1], frame_n[i, 2]
        # graph test on the vertex normals of the sample
        for k in range(cnt):
            q = indices[start + k]
            if normals[q, 0] * n0 + normals[q, 1] * n1 + normals[q, 2] * n2 <= 0.0:
                flag |= 4
                break
        h = 0.0
        rmax = 0.0
        for k in range(cnt):
            q = indices[start + k]
            d0 = verts[q, 0] - verts[s, 0]
            d1 = verts[q, 1] - verts[s, 1]
            d2 = verts[q, 2] - verts[s, 2]
            x = d0 * frame_e1[i, 0] + d1 * frame_e1[i, 1] + d2 * frame_e1[i, 2]
            y = d0 * frame_e2[i, 0] + d1 * frame_e2[i, 1] + d2 * frame_e2[i, 2]
            zs[k] = d0 * n0 + d1 * n1 + d2 * n2
            us[k] = x
            vs[k] = y
            ax = abs(x)
            ay = abs(y)
            if ax > h:
                h = ax
            if ay > h:
                h = ay
            if distance[start + k] > rmax:
                rmax = distance[start + k]
        r = radius[i] if np.isfinite(radius[i]) else rmax
        hinv = 1.0 / h if h > 0.0 else 1.0
        for p in range(7):
            for q in range(7):
                M[p, q] = 0.0
        for p in range(4):
            for q in range(4):
                Bz[p, q] = 0.0
        for k in range(cnt):
            u = us[k] * hinv
            v = vs[k] * hinv
            us[k] = u
            vs[k] = v
            pu[0] = 1.0
            pv[0] = 1.0
            for p in range(1, 7):
                pu[p] = pu[p - 1] * u
                pv[p] = pv[p - 1] * v
            for p in range(7):
                for q in range(7):
                    M[p, q] += pu[p] * pv[q]
            zk = zs[k]
            for p in range(4):
                zp = zk * pu[p]
                for q in range(4):
                    Bz[p, q] += zp * pv[q]
        for lev in range(n_levels):
            nc = ncoefs[lev]
            if cnt < nc:
                flag |= 1
                continue
            tr = 0.0
            for a in range(nc):
                ia = exps[lev, a, 0]
                ja = exps[lev, a, 1]
                b[a] = Bz[ia, ja]
                for c in range(nc):
                    G[a, c] = M[ia + exps[lev, c, 0], ja + exps[lev, c, 1]]
                    G0[a, c] = G[a, c]
                tr += G[a, a]
            if not (tr > 0.0) or not _cholesky_inplace(G, nc):
                flag |= 2
                continue
            # trace bounds: 1/(tr G tr G^-1) <= lmin/lmax <= nc^2/(tr G tr G^-1)
            for a in range(nc):
                Linv[a, a] = 1.0 / G[a, a]
                for c in range(a):
                    t = 0.0
                    for k in range(c, a):
                        t += G[a, k] * Linv[k, c]
                    Linv[a, c] = -t / G[a, a]
            trinv = 0.0
            for a in range(nc):
                for c in range(a + 1):
                    trinv += Linv[a, c] * Linv[a, c]
            lo = 1.0 / (tr * trinv)
            if nc * nc * lo < rcond:
                flag |= 2
                continue
            if lo < rcond:
                ev = np.linalg.eigvalsh(G0[:nc, :nc].copy())
                if not (ev[0] > rcond * ev[nc - 1]):
                    flag |= 2
                    continue
            # solve L L^T c = b
            for a in range(nc):
                t = b[a]
                for k in range(a):
                    t -= G[a, k] * coef[k]
                coef[a] = t / G[a, a]
            for a in range(nc - 1, -1, -1):
                t = coef[a]
                for k in range(a + 1, nc):
                    t -= G[k, a] * coef[k]
                coef[a] = t / G[a, a]
            # residual from the samples, not from z'z - 2c'b + c'Gc, which cancels badly
            ss = 0.0
            for k in range(cnt):
                u = us[k]
                v = vs[k]
                pu[1] = u
                pu[2] = u * u
                pu[3] = pu[2] * u
                pv[1] = v
                pv[2] = v * v
                pv[3] = pv[2] * v
                f = 0.0
                for a in range(nc):
                    f += coef[a] * pu[exps[lev, a, 0]] * pv[exps[lev, a, 1]]
                e = zs[k] - f
                ss += e * e
            err_out[i] = np.sqrt(ss / cnt) / r if r > 0.0 else np.nan
            fx = 0.0
            fy = 0.0
            fxx = 0.0
            fxy = 0.0
            fyy = 0.0
            for a in range(nc):
                ex = exps[lev, a, 0]
                ey = exps[lev, a, 1]
                if ex == 1 and ey == 0:
                    fx = coef[a] * hinv
                elif ex == 0 and ey == 1:
                    fy = coef[a] * hinv
                elif ex == 2 and ey == 0:
                    fxx = 2.0 * coef[a] * hinv * hinv
                elif ex == 1 and ey == 1:
                    fxy = coef[a] * hinv * hinv
                elif ex == 0 and ey == 2:
                    fyy = 2.0 * coef[a] * hinv * hinv
            d_out[i, 0] = fx
            d_out[i, 1] = fy
            d_out[i, 2] = fxx
            d_out[i, 3] = fxy
            d_out[i, 4] = fyy
            model_out[i] = codes[lev]
            break
        flag_out[i] = flag


# --------------------------------------------------------------------------------------------
# numpy reference: the same algorithm batched over seeds (zero-weight padding)


def _fit_numpy(
    verts,
    normals,
    frame_n,
    e1,
    e2,
    seed_ids,
    indptr,
    indices,
    distance,
    max_m,
    radius,
    chain,
    constant_term,
    rcond,
    chunk=1024,
):
    S = len(seed_ids)
    d = np.full((S, 5), np.nan)
    err = np.full(S, np.nan)
    counts = np.minimum(np.diff(indptr), max_m)
    flag = np.zeros(S, np.uint8)
    model_used = np.zeros(S, np.uint8)
    for c0 in range(0, S, chunk):
        sl = np.arange(c0, min(S, c0 + chunk))
        cnt = counts[sl]
        M = int(cnt.max()) if len(sl) else 0
        if M == 0:
            continue
        pos = indptr[sl][:, None] + np.arange(M)[None, :]
        w = np.arange(M)[None, :] < cnt[:, None]
        pos = np.where(w, pos, indptr[sl][:, None])
        q = indices[pos]
        rel = verts[q] - verts[seed_ids[sl]][:, None, :]
        x = np.einsum("smk,sk->sm", rel, e1[sl])
        y = np.einsum("smk,sk->sm", rel, e2[sl])
        z = np.einsum("smk,sk->sm", rel, frame_n[sl]) * w
        graph = np.any((np.einsum("smk,sk->sm", normals[q], frame_n[sl]) <= 0) & w, axis=1)
        flag[sl] |= np.where(graph, FLAG_GRAPH, 0).astype(np.uint8)
        h = np.max(np.where(w, np.maximum(np.abs(x), np.abs(y)), 0.0), axis=1)
        h = np.where(h > 0, h, 1.0)
        u = x / h[:, None]
        v = y / h[:, None]
        dist = np.where(w, distance[pos], 0.0)
        r = np.where(np.isfinite(radius[sl]), radius[sl], dist.max(axis=1))
        todo = np.ones(len(sl), bool)
        for model in chain:
            ex = _exponents(model, constant_term)
            nc = len(ex)
            few = todo & (cnt < nc)
            flag[sl[few]] |= FLAG_TOO_FEW
            act = np.flatnonzero(todo & ~few)
            if len(act) == 0:
                continue
            A = np.stack([u[act] ** i * v[act] ** j for i, j in ex], axis=-1) * w[act][..., None]
            G = np.einsum("smi,smj->sij", A, A)
            bb = np.einsum("smi,sm->si", A, z[act])
            ev = np.linalg.eigvalsh(G)
            ok = ev[:, 0] > rcond * ev[:, -1]
            flag[sl[act[~ok]]] |= FLAG_ILL_CONDITIONED
            act = act[ok]
            if len(act) == 0:
                continue
            coef = np.linalg.solve(G[ok], bb[ok][..., None])[..., 0]
            res = z[act] - np.einsum("smi,si->sm", A[ok], coef)
            err[sl[act]] = np.sqrt(np.sum(res**2, axis=1) / cnt[act]) / r[act]
            hh = h[act]
            col = {e: k for k, e in enumerate(ex)}
            scale = {(1, 0): 1 / hh, (0, 1): 1 / hh, (2, 0): 2 / hh**2, (1, 1): 1 / hh**2, (0, 2): 2 / hh**2}
            for k, e in enumerate([(1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]):
                d[sl[act], k] = coef[:, col[e]] * scale[e] if e in col else 0.0
            model_used[sl[act]] = MODEL_CODES[model]
            todo[act] = False
    return d, err, counts, flag, model_used


def _as_points(a, name):
    return validate.points3(a, name=name, rows="N")


def fit_patches(
    verts,
    normals,
    nbhd,
    *,
    model="spline",
    seeds=None,
    max_samples=None,
    radius_mm=None,
    constant_term=False,
    seed_normals=None,
    rcond=RCOND,
    backend="numba",
):
    """Fit one least-squares patch per seed vertex and return its curvatures.

    Parameters
    ----------
    verts, normals : (V, 3) array
        Vertex positions (mm, (z, y, x)) and unit normals into the lumen; the seed's normal is
        the patch's ``+z`` axis, and the graph test compares every sample's normal with it.
    nbhd : Neighbourhoods
        From ``tasks.neighbourhood``: ``indptr (S+1,)``, ``indices`` (vertex ids, seed first, BFS
        order), ``distance`` (pseudo-geodesic, mm) and ``seeds (S,)`` (``None`` = all vertices).
    model : {"spline", "quadratic", "paraboloid"}
        Bicubic (16 terms), the paper's 5-term quadratic, or the 3-term paraboloid.
    seeds : (S',) int array, optional
        Fit only these vertices; each must be a seed of ``nbhd``. Default: all of ``nbhd.seeds``.
    max_samples : int, optional
        Use only the first ``max_samples`` samples of each neighbourhood (BFS order: paper Fig. 4).
    radius_mm : float, optional
        The ``r`` of ``fit_error = e_rms / r``; default the largest sample distance per seed.
    constant_term : bool
        Add a constant term to the quadratic (the 6-term variant of docs/methods.md §c3).
    seed_normals : (S', 3) array, optional
        Frame normals replacing ``normals[seeds]`` (e.g. perturbed normals, paper Fig. 5).
    rcond : float
        Degeneracy gate on ``lambda_min / lambda_max`` of the scaled normal matrix.
    backend : {"numba", "numpy"}
        Compiled per-seed kernel, or the batched numpy reference (same results, slower).

    Returns
    -------
    dict of (S',) arrays
        ``k1, k2, H, K`` (mm^-1, lumen convention, k1 >= k2), ``fit_error`` (e_rms / r),
        ``n_samples``, ``flag`` (uint8, ``FLAG_*`` bits), ``model_used`` (uint8,
        ``MODEL_CODES``, 0 = none), ``fx, fy, fxx, fxy, fyy`` and ``seeds``.
    """
    verts = _as_points(verts, "verts")
    normals = _as_points(normals, "normals")
    if normals.shape != verts.shape:
        raise ValueError(f"normals shape {normals.shape} does not match verts {verts.shape}")
    if model not in _MODELS:
        raise ValueError(f"model must be one of {_MODELS}, got {model!r}")
    if backend not in ("numba", "numpy"):
        raise ValueError(f"backend must be 'numba' or 'numpy', got {backend!r}")
    samples = _patch_samples(nbhd, seeds, len(verts))  # seed_ids, then the samples' CSR
    max_m = np.iinfo(np.int64).max if max_samples is None else int(max_samples)
    if max_m < 1:
        raise ValueError(f"max_samples must be >= 1, got {max_samples}")
    frames = _seed_frames(normals, samples[0], seed_normals)
    if radius_mm is not None and not (float(radius_mm) > 0):
        raise ValueError(f"radius_mm must be > 0, got {radius_mm}")
    radius = np.full(len(samples[0]), np.nan if radius_mm is None else float(radius_mm))
    fit = _fit_numba if backend == "numba" else _fit_numpy
    d, err, n_samples, flag, model_used = fit(
        verts, normals, *frames, *samples, max_m, radius, _chain(model), constant_term, float(rcond)
    )
    k1, k2, H, K = principal_curvatures_from_derivatives(*d.T)
    bad = ~(np.isfinite(k1) & np.isfinite(k2))
    flag[bad] |= FLAG_NAN
    for a in (k1, k2, H, K):
        a[bad] = np.nan
    out = {"k1": k1, "k2": k2, "H": H, "K": K, "fit_error": err, "n_samples": n_samples, "flag": flag}
    out["model_used"] = model_used
    out.update((name, d[:, i]) for i, name in enumerate(("fx", "fy", "fxx", "fxy", "fyy")))
    out["seeds"] = samples[0]
    return out


def _patch_samples(nbhd, seeds, n_verts):
    """The neighbourhood rows of the seeds fitted: ``(seed_ids (S,), sub_ptr (S+1,), sub_idx,
    sub_dist)``, a CSR of sample vertex ids and their distances (mm) per seed."""
    indptr = np.asarray(nbhd.indptr, dtype=np.int64)
    indices = np.asarray(nbhd.indices, dtype=np.int64)
    distance = np.asarray(nbhd.distance, dtype=np.float64)
    nb_seeds = getattr(nbhd, "seeds", None)
    n_nb = len(indptr) - 1
    nb_seeds = np.arange(n_nb) if nb_seeds is None else np.asarray(nb_seeds, dtype=np.int64)
    if len(nb_seeds) != n_nb or len(indices) != indptr[-1] or len(distance) != len(indices):
        raise ValueError("nbhd arrays are inconsistent (indptr, indices, distance, seeds)")
    if len(indices) and (indices.min() < 0 or indices.max() >= n_verts):
        raise ValueError("nbhd.indices refers to vertices outside verts")
    if seeds is None:
        rows = np.arange(n_nb)
    else:
        seeds = np.asarray(seeds, dtype=np.int64).ravel()
        order = np.argsort(nb_seeds, kind="stable")
        k = np.searchsorted(nb_seeds, seeds, sorter=order)
        k = np.minimum(k, max(n_nb - 1, 0))
        rows = order[k] if n_nb else k
        if n_nb == 0 or np.any(nb_seeds[rows] != seeds):
            raise ValueError("seeds contains vertices that are not seeds of nbhd")
    sub_ptr = np.concatenate([[0], np.cumsum(indptr[rows + 1] - indptr[rows])]).astype(np.int64)
    if np.array_equal(rows, np.arange(n_nb)):
        return nb_seeds[rows], sub_ptr, indices, distance
    take = np.repeat(indptr[rows] - sub_ptr[:-1], np.diff(sub_ptr)) + np.arange(sub_ptr[-1])
    return nb_seeds[rows], sub_ptr, indices[take], distance[take]


def _seed_frames(normals, seed_ids, seed_normals):
    """Unit frame normals of the seeds and their tangents ``(n, e1, e2)``, each (S, 3)."""
    S = len(seed_ids)
    if seed_normals is None:
        frame_n = normals[seed_ids]
    else:
        frame_n = _as_points(seed_normals, "seed_normals")
        if len(frame_n) != S:
            raise ValueError(f"seed_normals has {len(frame_n)} rows, expected {S}")
    if not S:
        z = np.zeros((0, 3))
        return z, z, z
    fn = np.linalg.norm(frame_n, axis=1, keepdims=True)
    if not np.all(fn > 0):
        raise ValueError("normals of some seeds are zero or not finite")
    frame_n = frame_n / fn
    e1, e2 = local_frames(frame_n)
    return frame_n, e1, e2


def _fit_numba(
    verts,
    normals,
    frame_n,
    e1,
    e2,
    seed_ids,
    sub_ptr,
    sub_idx,
    sub_dist,
    max_m,
    radius,
    chain,
    constant_term,
    rcond,
):
    """:func:`_fit_kernel` with its model tables and output buffers (signature of :func:`_fit_numpy`)."""
    exps = np.zeros((len(chain), 16, 2), np.int64)
    ncoefs = np.zeros(len(chain), np.int64)
    codes = np.zeros(len(chain), np.uint8)
    for lev, mname in enumerate(chain):
        ex = _exponents(mname, constant_term)
        exps[lev, : len(ex)] = ex
        ncoefs[lev] = len(ex)
        codes[lev] = MODEL_CODES[mname]
    S = len(seed_ids)
    d = np.empty((S, 5))
    err = np.empty(S)
    n_samples = np.empty(S, np.int64)
    flag = np.empty(S, np.uint8)
    model_used = np.empty(S, np.uint8)
    _fit_kernel(
        verts,
        normals,
        frame_n,
        e1,
        e2,
        seed_ids,
        sub_ptr,
        sub_idx,
        sub_dist,
        max_m,
        radius,
        exps,
        ncoefs,
        codes,
        rcond,
        d,
        err,
        n_samples,
        flag,
        model_used,
    )
    return d, err, n_samples, flag, model_used


def two_stage_curvature(
    verts,
    normals,
    indptr,
    indices,
    *,
    r1=5.0,
    r2=3.0,
    second="quadratic",
    tau=TAU,
    seeds=None,
    constant_term=False,
    block_size=16384,
):
    """The paper's two-stage patch method (Sec. 2.2.3, Fig. 7).

    Stage 1 fits the bicubic on the pseudo-geodesic neighbourhood of radius ``r1``. Where its
    fit error ``e_rms / r1`` exceeds ``tau``, the graph test fails or no fit was possible, stage
    2 refits on radius ``r2`` with ``second``. Where stage 2 still has eps > tau, its result is
    kept and ``flag`` has ``FLAG_FIT_ERROR``. Where stage 2 fails the graph test or cannot be
    fitted (thin fold crests), the quadratic is refitted on the smaller radii of
    ``FALLBACK_RADII`` below ``r2`` in turn (``stage`` 3, ``FLAG_FALLBACK``); only where all of
    them fail are the curvatures NaN (``FLAG_NAN``).

    Parameters
    ----------
    verts, normals : (V, 3) array
        Vertices (mm, z/y/x) and unit normals into the lumen.
    indptr, indices : 1-D int arrays
        Vertex adjacency in CSR form (``tasks.neighbourhood.mesh_adjacency``).
    r1, r2 : float
        Stage radii in mm (the paper uses r2 < r1, but it is not required).
    second : {"quadratic", "spline"}
        Stage-2 model.
    tau : float
        Threshold on the dimensionless fit error ``e_rms / r``.
    seeds : (S,) int array, optional
        Vertices to compute; default all.
    constant_term : bool
        Passed to the quadratic fits (see ``fit_patches``).
    block_size : int
        Seeds per block: neighbourhoods are built and fitted block by block, which bounds
        memory (about 1.5 kB per seed at r1 = 5 mm) without changing any result.

    Returns
    -------
    dict of (S,) arrays
        ``k1, k2, H, K`` (mm^-1, lumen convention), ``stage`` (uint8: 1, 2, or 3 = fallback),
        ``fit_error`` (of the stage used), ``fit_error_stage1``, ``n_samples`` (of the stage
        used), ``flag`` (uint8, flags of the stage used plus ``FLAG_FIT_ERROR``), ``seeds``.
    """
    if second not in ("quadratic", "spline"):
        raise ValueError(f"second must be 'quadratic' or 'spline', got {second!r}")
    if not (tau > 0):
        raise ValueError(f"tau must be > 0, got {tau}")
    if not (r1 > 0 and r2 > 0):
        raise ValueError(f"radii must be > 0, got r1={r1}, r2={r2}")
    if int(block_size) < 1:
        raise ValueError(f"block_size must be >= 1, got {block_size}")
    from .neighbourhood import prepare_graph

    verts = _as_points(verts, "verts")
    seeds = np.arange(len(verts)) if seeds is None else np.asarray(seeds, dtype=np.int64).ravel()
    graph = prepare_graph(verts, indptr, indices)  # once, not per block and stage
    parts = [
        _two_stage_block(
            verts,
            normals,
            graph,
            seeds[k : k + int(block_size)],
            r1,
            r2,
            second,
            tau,
            constant_term,
        )
        for k in range(0, max(len(seeds), 1), int(block_size))
    ]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _two_stage_block(verts, normals, graph, seeds, r1, r2, second, tau, constant_term):
    from .neighbourhood import pseudo_geodesic_neighbourhood

    indptr = indices = None  # the searches read the prepared graph
    nb1 = pseudo_geodesic_neighbourhood(verts, indptr, indices, r1, seeds=seeds, graph=graph)
    s1 = fit_patches(verts, normals, nb1, model="spline", radius_mm=r1, constant_term=constant_term)
    out = {k: s1[k].copy() for k in ("k1", "k2", "H", "K", "fit_error", "n_samples", "flag")}
    out["fit_error_stage1"] = s1["fit_error"]
    out["seeds"] = s1["seeds"]
    redo = ~(s1["fit_error"] <= tau) | ((s1["flag"] & (FLAG_GRAPH | FLAG_NAN)) != 0)
    out["stage"] = np.where(redo, 2, 1).astype(np.uint8)
    idx = np.flatnonzero(redo)
    if len(idx):
        nb2 = pseudo_geodesic_neighbourhood(verts, indptr, indices, r2, seeds=s1["seeds"][idx], graph=graph)
        s2 = fit_patches(verts, normals, nb2, model=second, radius_mm=r2, constant_term=constant_term)
        for k in ("k1", "k2", "H", "K", "fit_error", "n_samples", "flag"):
            out[k][idx] = s2[k]
        high = ~(s2["fit_error"] <= tau)
        # a large stage-2 fit error is flagged but kept (the paper uses the stage-2 fit as
        # is); only a patch that is not a graph over the tangent plane is unreliable
        fail = (s2["flag"] & (FLAG_GRAPH | FLAG_NAN)) != 0
        f = out["flag"]
        f[idx[high]] |= FLAG_FIT_ERROR
        todo = idx[fail]
        for r3 in (r for r in FALLBACK_RADII if r < r2):
            if not len(todo):
                break
            nb3 = pseudo_geodesic_neighbourhood(
                verts, indptr, indices, r3, seeds=s1["seeds"][todo], graph=graph
            )
            s3 = fit_patches(
                verts, normals, nb3, model="quadratic", radius_mm=r3, constant_term=constant_term
            )
            ok = (s3["flag"] & (FLAG_GRAPH | FLAG_NAN)) == 0
            for k in ("k1", "k2", "H", "K", "fit_error", "n_samples"):
                out[k][todo[ok]] = s3[k][ok]
            high3 = np.where(s3["fit_error"][ok] <= tau, 0, FLAG_FIT_ERROR).astype(np.uint8)
            f[todo[ok]] = s3["flag"][ok] | FLAG_FALLBACK | high3
            out["stage"][todo[ok]] = 3
            todo = todo[~ok]
        f[todo] |= FLAG_NAN
        for k in ("k1", "k2", "H", "K"):
            out[k][todo] = np.nan
    return out
