"""The scanner's blur (PSF) in the curvature of a CT iso-surface: estimate it, undo it.

A Gaussian blur of standard deviation ``sigma`` applied to the indicator of a solid moves the
level sets of the result, to first order in ``sigma^2``, by mean-curvature flow for the time
``t = sigma^2 / 2``: each point moves toward its centres of curvature with speed
``h = k1 + k2`` (a sphere of radius R: ``r^2 = R^2 - 2 sigma^2``; a cylinder:
``r^2 = R^2 - sigma^2``). The -480 HU surface that marching cubes meshes is that level set, so
a mesh-faithful estimator reads a small polyp too curved (+9 % on a 2.5 mm ball at
``sigma = 0.7 mm``).

**Undoing it (lumen convention, docs/methods.md §b: normal n into the lumen, k > 0 where the
surface bends toward n).** The blur displaced the true surface by ``f = t h`` along n. A normal
displacement ``f`` changes the shape operator to ``S + f S^2 + Hess f`` (first order; ``Hess``
the tangential Hessian). So, with ``H = h / 2``::

    S_true = S (I + sigma^2 H S)^-1 - sigma^2 Hess H

The first term is the parallel-surface formula (exact for spheres and cylinders, where H is
constant), per principal curvature ``k / (1 + sigma^2 H k)``; the second matters where H varies
on the scale of the blur: on a fold crest, whose flanks stay where they are while the tip
recedes (the tip's curvature hardly changes, and the first term alone would read it 12-25 %
flat), and at the foot of a polyp, where the cap meets the wall. ``Hess H`` comes from a
Gaussian-weighted quadratic fit of the estimator's own H over a pseudo-geodesic disc.

**Estimating sigma** (:func:`edge_profile`, :func:`psf_sigma`): across the wall the CT is a
blurred step, ``A + C Phi(-d / sigma)`` at signed distance d from the mid level the mesh
lies on (its steepest slope ``C / (sigma sqrt(2 pi))`` is what sets sigma). The voxels near
about 2000 vertices spread over the mesh (800-1000 in a third of the bands of a long colon:
:func:`profile_picks`) are binned by their distance to the mesh's
tangent plane (raw voxel values: no derivative filter or interpolation adds its own blur), and
one step is fitted to the binned means of the whole dataset: sigma, the contrast, the plateau
and a small offset of the level, robustly (soft L1).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numba import njit

from .candidates import surface_area
from .patch import local_frames

__all__ = [
    "PROFILE_BANDS",
    "PSF_DEFAULTS",
    "SIGMA_RANGE_MM",
    "TISSUE_SIDE",
    "add_profiles",
    "applied_sigma",
    "apply_blur",
    "blur_terms",
    "blur_weight",
    "edge_profile",
    "hessian_of_field",
    "profile_picks",
    "profile_vertices",
    "psf_sigma",
    "undo_blur",
]

#: ``hess_mm``: smallest radius (mm) of the disc the Hessian of H is fitted on (the fit uses the
#: seed's own patch radius where that is larger); ``gate``: :func:`blur_weight`.
PSF_DEFAULTS = {"hess_mm": 1.5, "hess_cap_mm": 5.0, "gate": (0.4, 0.5)}


# one compiled loop per seed, hence its length
@njit(cache=True, nogil=True)
def _hessian_kernel(verts, normals, field, e1, e2, seeds, rows, indptr, indices, distance, radius, out):
    """Gaussian-weighted (sigma = radius / 2) quadratic fit of ``field`` around each seed:
    ``f(u, v) = f0 + g.(u, v) + (A u^2 + 2 B uv + C v^2) / 2``; out[i] = (A, B, C, n).

    Seed i's neighbourhood is CSR row ``rows[i]``. The fit is in units of the radius
    (u / r, v / r), solved by a Cholesky factorisation whose pivots must stay above 1e-9 of
    the largest diagonal term (else NaN: too few or too aligned samples).
    """
    M = np.empty((6, 6))
    rhs = np.empty(6)
    x = np.empty(6)
    for i in range(seeds.shape[0]):
        s = seeds[i]
        r = radius[i]
        inv2 = 1.0 / (2.0 * (0.5 * r) ** 2)
        for a in range(6):
            rhs[a] = 0.0
            for b in range(6):
                M[a, b] = 0.0
        n0z, n0y, n0x = normals[s, 0], normals[s, 1], normals[s, 2]
        cnt = 0
        j = rows[i]
        for k in range(indptr[j], indptr[j + 1]):
            d = distance[k]
            if d >= r:
                continue
            q = indices[k]
            fq = field[q]
            if not np.isfinite(fq):
                continue
            if normals[q, 0] * n0z + normals[q, 1] * n0y + normals[q, 2] * n0x <= 0.0:
                continue  # the far side of a thin fold
            dz = verts[q, 0] - verts[s, 0]
            dy = verts[q, 1] - verts[s, 1]
            dx = verts[q, 2] - verts[s, 2]
            u = (dz * e1[i, 0] + dy * e1[i, 1] + dx * e1[i, 2]) / r
            v = (dz * e2[i, 0] + dy * e2[i, 1] + dx * e2[i, 2]) / r
            w = np.exp(-d * d * inv2)
            x[0] = 1.0
            x[1] = u
            x[2] = v
            x[3] = 0.5 * u * u
            x[4] = u * v
            x[5] = 0.5 * v * v
            for a in range(6):
                wa = w * x[a]
                rhs[a] += wa * fq
                for b in range(a, 6):
                    M[a, b] += wa * x[b]
            cnt += 1
        out[i, 0] = np.nan
        out[i, 1] = np.nan
        out[i, 2] = np.nan
        out[i, 3] = cnt
        if cnt < 10:
            continue
        # Cholesky (upper triangle, in place), then the two triangular solves
        big = 0.0
        for a in range(6):
            big = max(big, M[a, a])
        ok = big > 0.0
        for a in range(6):
            if not ok:
                break
            for b in range(a):
                f = M[b, a]
                for c in range(a, 6):
                    M[a, c] -= f * M[b, c]
            if M[a, a] <= 1e-9 * big:
                ok = False
                break
            p = np.sqrt(M[a, a])
            for c in range(a, 6):
                M[a, c] /= p
        if not ok:
            continue
        for a in range(6):  # U^T y = rhs
            t = rhs[a]
            for b in range(a):
                t -= M[b, a] * x[b]
            x[a] = t / M[a, a]
        for a in range(5, -1, -1):  # U z = y
            t = x[a]
            for b in range(a + 1, 6):
                t -= M[a, b] * x[b]
            x[a] = t / M[a, a]
        r2 = r * r
        out[i, 0] = x[3] / r2
        out[i, 1] = x[4] / r2
        out[i, 2] = x[5] / r2


def hessian_of_field(
    verts: np.ndarray,
    normals: np.ndarray,
    field: np.ndarray,
    nbhd,
    radius: np.ndarray,
    rows: np.ndarray | None = None,
) -> np.ndarray:
    """Tangential Hessian of a per-vertex field around each seed of ``nbhd``.

    Parameters
    ----------
    verts, normals : (V, 3) array
        Vertices (mm) and unit normals; the frame at a seed is ``local_frames(normals[seed])``.
    field : (V,) array
        Values per vertex (NaN: not known, left out).
    nbhd : Neighbourhoods
        Pseudo-geodesic neighbourhoods (``tasks.neighbourhood``) of the seeds, at least ``radius``.
    radius : (S,) array
        Disc radius per seed (mm); Gaussian weight of sigma ``radius / 2``.
    rows : (S,) int array, optional
        Fit only the seeds at these positions of ``nbhd`` (default all).

    Returns
    -------
    (S, 3) array
        ``(A, B, C)``: the Hessian ``[[A, B], [B, C]]`` in the seed's frame (NaN: fewer than 10
        samples or an ill-conditioned fit).
    """
    all_seeds = np.asarray(nbhd.seeds, dtype=np.int64)
    rows = np.arange(len(all_seeds)) if rows is None else np.asarray(rows, dtype=np.int64)
    seeds = all_seeds[rows]
    out = np.empty((len(seeds), 4))
    if len(seeds):
        e1, e2 = local_frames(normals[seeds])
        _hessian_kernel(
            verts,
            normals,
            np.asarray(field, dtype=np.float64),
            np.ascontiguousarray(e1),
            np.ascontiguousarray(e2),
            seeds,
            rows,
            np.asarray(nbhd.indptr, dtype=np.int64),
            np.asarray(nbhd.indices, dtype=np.int64),
            np.asarray(nbhd.distance, dtype=np.float64),
            np.asarray(radius, dtype=np.float64),
            out,
        )
    return out[:, :3]


def undo_blur(Sop: np.ndarray, hess: np.ndarray | None, sigma: float) -> np.ndarray:
    """The true surface's shape operator from the blurred level set's (module docstring; the
    definition, of which :func:`apply_blur` is the compiled, weighted form).

    Parameters
    ----------
    Sop : (S, 3) array
        ``(a, b, c)`` of the measured shape operator ``[[a, b], [b, c]]`` (mm^-1, lumen
        convention) in some tangent frame.
    hess : (S, 3) array or None
        ``(A, B, C)``, the Hessian of the measured H in the same frame (mm^-3); NaN or None:
        the parallel-surface term alone.
    sigma : float
        PSF sigma, mm.

    Returns
    -------
    (S, 3) array
        ``S (I + sigma^2 H S)^-1 - sigma^2 Hess H``.
    """
    a, b, c = (np.asarray(Sop[:, j], dtype=np.float64) for j in range(3))
    s2 = float(sigma) ** 2
    H = 0.5 * (a + c)
    # M = I + s2 H S; S M^-1 (S and M commute: M is a polynomial in S)
    ma, mb, mc = 1.0 + s2 * H * a, s2 * H * b, 1.0 + s2 * H * c
    det = ma * mc - mb * mb
    with np.errstate(invalid="ignore", divide="ignore"):
        ia, ib, ic = mc / det, -mb / det, ma / det
    out = np.stack([a * ia + b * ib, a * ib + b * ic, b * ib + c * ic], axis=1)
    # a blur too strong for this curvature (det <= 0, only on a sharp saddle: the level
    # set has no parallel pre-image): leave the measurement as it is
    bad = ~(det > 0.05)
    out[bad] = np.column_stack([a, b, c])[bad]
    if hess is not None:
        h = np.nan_to_num(np.asarray(hess, dtype=np.float64), nan=0.0)
        out -= s2 * h
    return out


def _kept_rows(kept: list, want: np.ndarray):
    """Where the seeds ``want`` are in the kept ``(nbhd, rows)`` blocks: a list of (nbhd, rows
    in it, positions in ``want``); None if a seed is in none of them."""
    if not kept:
        return None
    cand = np.concatenate([np.asarray(nb.seeds)[r] for nb, r in kept])
    block = np.concatenate([np.full(len(r), k) for k, (_, r) in enumerate(kept)])
    row = np.concatenate([r for _, r in kept])
    order = np.argsort(cand, kind="stable")
    pos = np.minimum(np.searchsorted(cand[order], want), len(cand) - 1)
    hit = order[pos]
    if not np.array_equal(cand[hit], want):
        return None
    out = []
    for k, (nb, _) in enumerate(kept):
        at = np.flatnonzero(block[hit] == k)
        if len(at):
            out.append((nb, row[hit[at]], at))
    return out


def blur_weight(kmax: np.ndarray, sigma: float, gate: tuple[float, float] | None = None) -> np.ndarray:
    """Weight (0..1) of the correction: 1 where ``sigma |k|max <= gate[0]``, 0 from ``gate[1]``
    (the definition; :func:`apply_blur` computes it row by row, compiled).

    The correction is first order in ``(sigma k)^2``. Beyond ``sigma |k| = 0.5`` (a radius of
    curvature under two sigma: a thin fold's crest at sigma 0.6-0.7 mm, no polyp of the
    paper's size classes) its two terms are each large and nearly cancel, and what is left
    is noise: the measurement is kept there.
    """
    lo, hi = PSF_DEFAULTS["gate"] if gate is None else gate
    x = float(sigma) * np.nan_to_num(np.asarray(kmax, dtype=np.float64), nan=np.inf)
    return np.clip((hi - x) / (hi - lo), 0.0, 1.0)


def blur_terms(
    verts: np.ndarray,
    normals: np.ndarray,
    graph,
    seeds: np.ndarray,
    shape_at: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, list]],
    *,
    fine_mm: float,
    hess_mm: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What the blur correction of ``seeds`` needs of an estimator, before sigma is known.

    ``shape_at(ids)`` returns ``(Sop (n, 3), radius (n,), n_samples (n,), kept, field_Sop)``
    (Sop in the frames ``local_frames(normals[ids])``, each row independent of the others;
    ``kept`` a list of ``(nbhd, rows)``: the ``fine_mm`` neighbourhoods it searched and the rows
    of them that are its vertex-level seeds, reused here, or empty; ``field_Sop`` the shape
    operators whose H the Hessian fit reads, Sop itself or, for the adaptive estimators, their
    fits where the crest ball replaced them, so that the ball changes no other vertex). The
    Hessian of H is fitted for the seeds whose patch radius is at most ``fine_mm`` (the weakly curved wall, patches beyond
    it, gets the parallel-surface term alone: its H varies too slowly for the Hessian term to
    matter), on a disc of radius ``clip(radius, hess_mm, fine_mm)``, which needs ``shape_at``
    on every vertex of those discs (a chunk needs ``fine_mm`` more halo).

    Returns ``(Sop, radius, n_samples, hess)`` for ``seeds``: the estimator's own values and
    the Hessian ``(A, B, C)`` in the same frames (NaN where not fitted). None of it depends on
    sigma, so the distributed workflow computes it while sigma is being measured and
    :func:`apply_blur` finishes it.
    """
    from .neighbourhood import pseudo_geodesic_neighbourhood

    hess_mm = PSF_DEFAULTS["hess_mm"] if hess_mm is None else float(hess_mm)
    if not (0.0 < hess_mm <= fine_mm):
        raise ValueError(f"hess_mm must be in (0, {fine_mm}] mm, got {hess_mm}")
    seeds = np.asarray(seeds, dtype=np.int64)
    Sop, radius, n_samples, kept, field_S = shape_at(seeds)
    H = 0.5 * (field_S[:, 0] + field_S[:, 2])
    hess = np.full((len(seeds), 3), np.nan)
    # every fine seed, whatever its blur weight will be (a crest the weight leaves alone
    # costs one fit more; sigma is not known yet)
    fine = np.flatnonzero(radius <= fine_mm)
    if len(fine):
        cap = min(fine_mm, PSF_DEFAULTS["hess_cap_mm"])
        blocks = _kept_rows(kept, seeds[fine]) if cap == fine_mm else None
        if blocks is None:  # (a smaller cap, or a neighbourhood not kept): search again
            nb = pseudo_geodesic_neighbourhood(verts, None, None, cap, seeds=seeds[fine], graph=graph)
            blocks = [(nb, np.arange(len(fine)), np.arange(len(fine)))]
        # H on every vertex the discs reach (the estimator run again where it is not known)
        field = np.full(len(verts), np.nan)
        field[seeds] = H
        reached = np.zeros(len(verts), bool)
        for nb, _, _ in blocks:
            reached[nb.indices] = True
        extra = np.flatnonzero(reached & np.isnan(field))
        if len(extra):
            Se = shape_at(extra)[4]
            field[extra] = 0.5 * (Se[:, 0] + Se[:, 2])
        rho = np.clip(radius[fine], hess_mm, cap)
        for nb, rows, at in blocks:
            hess[fine[at]] = hessian_of_field(verts, normals, field, nb, rho[at], rows=rows)
    return Sop, radius, n_samples, hess


def apply_blur(
    Sop: np.ndarray,
    hess: np.ndarray,
    sigma: float,
    gate: tuple[float, float] | None = None,
    keep: np.ndarray | None = None,
) -> np.ndarray:
    """The blur-corrected shape operators from :func:`blur_terms`' ``Sop`` and ``hess``:
    :func:`undo_blur`, weighted by :func:`blur_weight` (a seed of weight 0, or marked in the
    (S,) bool ``keep``, keeps ``Sop`` bit for bit, its Hessian unread). One compiled pass over the rows: on a whole paper-scale mesh
    (the merge task) the numpy form's temporaries cost more than the arithmetic."""
    lo, hi = PSF_DEFAULTS["gate"] if gate is None else gate
    Sop = np.ascontiguousarray(Sop, dtype=np.float64)
    hess = np.ascontiguousarray(hess, dtype=np.float64)
    if Sop.ndim != 2 or Sop.shape[1] != 3 or hess.shape != Sop.shape:
        raise ValueError(f"Sop and hess must be (S, 3) arrays, got {Sop.shape} and {hess.shape}")
    keep = np.zeros(len(Sop), bool) if keep is None else np.asarray(keep, dtype=bool)
    if keep.shape != (len(Sop),):
        raise ValueError(f"keep must be ({len(Sop)},) bool, got shape {keep.shape}")
    out = np.empty_like(Sop)
    _apply_blur_rows(Sop, hess, float(sigma), float(sigma) ** 2, float(lo), float(hi), keep, out)
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _apply_blur_rows(Sop, hess, sigma, s2, lo, hi, keep, out):
    # blur_weight and undo_blur row by row, in their operations' order (tests compare them)
    big = 1.7976931348623157e308  # nan_to_num's image of an infinite Hessian
    for i in range(Sop.shape[0]):
        a, b, c = Sop[i, 0], Sop[i, 1], Sop[i, 2]
        if keep[i]:
            out[i, 0], out[i, 1], out[i, 2] = a, b, c
            continue
        H = 0.5 * (a + c)
        d = H * H - (a * c - b * b)
        if d < 0.0:
            d = 0.0
        kmax = abs(H) + np.sqrt(d)
        # blur_weight's nan_to_num: NaN -> inf, inf -> the largest double
        x = sigma * (np.inf if np.isnan(kmax) else (big if kmax == np.inf else kmax))
        w = (hi - x) / (hi - lo)
        if w < 0.0:
            w = 0.0
        elif w > 1.0:
            w = 1.0
        ma, mb, mc = 1.0 + s2 * H * a, s2 * H * b, 1.0 + s2 * H * c
        det = ma * mc - mb * mb
        if det > 0.05:
            ia, ib, ic = mc / det, -mb / det, ma / det
            ua, ub, uc = a * ia + b * ib, a * ib + b * ic, b * ib + c * ic
        else:  # no parallel pre-image: the measurement as it is
            ua, ub, uc = a, b, c
        if w > 0.0:  # the Hessian of a seed the weight leaves alone is never read
            h = (hess[i, 0], hess[i, 1], hess[i, 2])
            ua -= s2 * (0.0 if np.isnan(h[0]) else max(-big, min(big, h[0])))
            ub -= s2 * (0.0 if np.isnan(h[1]) else max(-big, min(big, h[1])))
            uc -= s2 * (0.0 if np.isnan(h[2]) else max(-big, min(big, h[2])))
        out[i, 0] = a + w * (ua - a)
        out[i, 1] = b + w * (ub - b)
        out[i, 2] = c + w * (uc - c)


#: Signed-distance window (mm, along the normal into the lumen) and bin width of the edge
#: profile :func:`psf_sigma` fits.
PROFILE_WINDOW_MM = (-2.0, 3.0)
#: ``(k, lo, hi)``: :func:`psf_sigma` fits the tissue side out to ``clip(k sigma0, lo, hi)`` mm.
#: A colon wall is 1.5-3 mm thick with fat (-100 HU) behind it, which lowers the far end of the
#: step and so the fitted sigma (six paper-scale synthetic datasets, against their effective
#: blur, PSF and partial volume: 7-16 % low with 2 mm, 4-8 % with 1 mm); but under 1.5 sigma of
#: tissue the plateau is not reached and the fit trades contrast for sigma (a sigma of 1 mm
#: read 12 % low with 1 mm). The thick-tissue phantoms move by at most 1.7 points
#: (docs/curvature.md).
TISSUE_SIDE = (1.5, 1.0, 2.0)
PROFILE_BIN_MM = 0.05


def profile_vertices(verts: np.ndarray, faces: np.ndarray | None = None, n_sample: int = 2000) -> np.ndarray:
    """About ``n_sample`` vertices spread over the surface, chosen by position only: in each
    cell of a grid of spacing L (L^2 = area / n_sample, on a 0.25 mm scale so that rounding
    never moves it), the vertex nearest the cell's centre (ties by position)."""
    verts = np.asarray(verts, dtype=np.float64)
    if len(verts) == 0:
        return np.zeros(0, np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3 or not np.isfinite(verts).all():
        raise ValueError(
            f"verts must be finite (V, 3) positions, got shape {verts.shape} or a non-finite one"
        )
    if faces is not None and len(faces):
        area = surface_area(verts, faces)
    else:
        area = 0.5 * len(verts)  # about 0.5 mm^2 per vertex of a CT mesh
    L = max(0.25, 0.25 * round(4.0 * np.sqrt(area / max(n_sample, 1))))
    lo, span = _cell_box(verts, float(L))
    # a slot (16 bytes) per cell of the box, at most 4 per vertex (plus 16 MB): else the sort
    if float(np.prod(span)) <= 4.0 * len(verts) + 1e6:
        return _cell_centre_picks(verts, float(L), lo, span.astype(np.int64))
    return _cell_centre_picks_sorted(verts, L)


@njit(cache=True, nogil=True)
def _cell_box(verts, L):
    """The lowest cell floor(verts / L) and the box's cell counts, both float (3,) (counts
    are cast once they are known to be small)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i in range(verts.shape[0]):
        for a in range(3):
            c = np.floor(verts[i, a] / L)
            lo[a], hi[a] = min(lo[a], c), max(hi[a], c)
    return lo, hi - lo + 1


@njit(cache=True, nogil=True)
def _cell_centre_picks(verts, L, lo, span):
    # one pass in index order over a dense grid of cells (the bounding box's): a vertex
    # replaces its cell's pick when nearer the centre, or as near and first in (z, y, x)
    # order, so the picks are those of the sorting form below, bit for bit
    best = np.full(span[0] * span[1] * span[2], -1, np.int64)
    best_off = np.empty(best.shape[0])
    for i in range(verts.shape[0]):
        c0, c1, c2 = np.floor(verts[i, 0] / L), np.floor(verts[i, 1] / L), np.floor(verts[i, 2] / L)
        d0 = verts[i, 0] - (c0 + 0.5) * L
        d1 = verts[i, 1] - (c1 + 0.5) * L
        d2 = verts[i, 2] - (c2 + 0.5) * L
        off = np.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
        k = (np.int64(c0 - lo[0]) * span[1] + np.int64(c1 - lo[1])) * span[2] + np.int64(c2 - lo[2])
        j = best[k]
        if j < 0 or off < best_off[k]:
            best[k], best_off[k] = i, off
        elif off == best_off[k]:
            for a in range(3):
                if verts[i, a] != verts[j, a]:
                    if verts[i, a] < verts[j, a]:
                        best[k] = i
                    break
    n = 0
    for k in range(best.shape[0]):
        if best[k] >= 0:
            best[n] = best[k]
            n += 1
    return np.sort(best[:n])


def _cell_centre_picks_sorted(verts: np.ndarray, L: float) -> np.ndarray:
    """:func:`_cell_centre_picks` by sorting the cells (a bounding box too sparse for a dense grid)."""
    cell = np.floor(verts / L)
    off = np.linalg.norm(verts - (cell + 0.5) * L, axis=1)
    # one integer per cell, ordered as (z, y, x) cells are: a sort of one key, not seven
    ci = (cell - cell.min(axis=0)).astype(np.int64)
    span = ci.max(axis=0) + 1
    key = (ci[:, 0] * span[1] + ci[:, 1]) * span[2] + ci[:, 2]
    order = np.argsort(key, kind="stable")
    k = key[order]
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    group = np.repeat(np.arange(len(start)), np.diff(np.r_[start, len(k)]))
    # the vertex nearest its cell's centre; a tie goes to the smallest z, then y, then x
    o = off[order]
    best = o == np.minimum.reduceat(o, start)[group]
    tied = order[best]
    pick = np.lexsort((verts[tied, 2], verts[tied, 1], verts[tied, 0], group[best]))
    g = group[best][pick]
    first = np.r_[True, g[1:] != g[:-1]]
    return np.sort(tied[pick][first])


#: ``(band_mm, every)``: of the n bands floor(z / band_mm) that hold picks, the edge profile is
#: measured in the 2nd, 2 + s-th, 2 + 2s-th, ... from the lowest, with the stride
#: s = min(every, n // 3) (at least 1): every band under six, every second for six to eight,
#: every third from nine, so at least three bands stay. Reading and cleansing the store again
#: is most of the sigma task's cost; on six paper-scale synthetic colons (11 bands) a third of
#: the bands gives sigma within 1.2 % of all of them, a spread set by how the wall varies along
#: the colon, not by the number of picks (twice as many picks in the same bands do not come
#: closer), and the task 1.5 -> 0.6 CPU s. One band of a short colon is not enough: on a
#: three-band test-scale colon the middle band alone read 10 % below all three
#: (docs/curvature.md, BENCHMARKS.md). The bands are fixed in space (absolute z), so a shifted
#: or z-flipped copy of a long scan may read sigma from other bands (within that 1.2 %).
PROFILE_BANDS = (40.0, 3)


def profile_picks(
    verts: np.ndarray, faces: np.ndarray | None = None, n_sample: int = 2000, bands=PROFILE_BANDS
) -> tuple[np.ndarray, np.ndarray]:
    """The vertices the edge profile is measured around: :func:`profile_vertices` in the bands
    of :data:`PROFILE_BANDS` (by position only), in (z, y, x) order, and the band (an integer,
    floor(z / band_mm)) of each, for a reader that takes the volume a band at a time."""
    verts = np.asarray(verts, dtype=np.float64)
    pick = profile_vertices(verts, faces, n_sample)
    # in (z, y, x) order (index order on a canonical mesh): the profile's sums then add the
    # same voxels in the same order on any numbering of the mesh
    pick = pick[np.lexsort((verts[pick, 2], verts[pick, 1], verts[pick, 0]))]
    band_mm, every = float(bands[0]), int(bands[1])
    band = np.floor(verts[pick, 0] / band_mm).astype(np.int64)
    held = np.unique(band)
    stride = max(1, min(every, len(held) // 3))
    if stride > 1:
        keep = np.isin(band, held[1::stride])
        pick, band = pick[keep], band[keep]
    return pick, band


def edge_profile(
    volume: np.ndarray,
    verts: np.ndarray,
    normals: np.ndarray,
    *,
    spacing,
    origin=(0.0, 0.0, 0.0),
    faces: np.ndarray | None = None,
    pick: np.ndarray | None = None,
    index_offset=(0, 0, 0),
    window: tuple[float, float] = PROFILE_WINDOW_MM,
    n_sample: int = 2000,
) -> dict:
    """Binned CT values against signed distance to the mesh, for :func:`psf_sigma`.

    Around vertices spread over the surface (:func:`profile_picks`: about ``n_sample`` over the
    whole mesh, kept in a third of its 40 mm bands of z; by position, not numbering), every
    voxel centre within 1.5 mm of the vertex's normal line and inside the window along it gets the distance ``(x - v) . n`` to the tangent plane of its
    nearest mesh vertex ``v`` (positive into the lumen) and enters a 0.05 mm bin. The voxels are
    point samples of the blurred scene, so no interpolation blurs the profile. A voxel counts
    once per picked vertex it is near, so the profiles of a partition of ``pick`` (each on its
    own region of the volume, :func:`add_profiles`) sum to the profile of the whole.

    Parameters
    ----------
    volume : (Z, Y, X) array
        The (cleansed) CT the mesh was taken from, HU.
    verts, normals : (V, 3) array
        Mesh vertices (mm, z/y/x) and unit normals into the lumen.
    spacing, origin : 3 floats
        mm, (z, y, x).
    faces : (F, 3) int array, optional
        The mesh's faces (its area sets the sampling grid; without them 0.5 mm^2 per vertex).
    pick : (P,) int array, optional
        The vertices to profile around (default: :func:`profile_picks`); ``volume`` must hold
        the voxels within 3 mm of them.
    index_offset : 3 ints
        ``volume`` is the region of a larger volume starting at this voxel index, ``origin``
        and ``spacing`` being the larger volume's (voxel positions are then computed exactly
        as on the whole volume, so regions give the same distances bit for bit).

    Returns
    -------
    dict
        ``edges`` (B + 1,) mm, ``count`` (B,), ``sum`` (B,) HU.
    """
    vol = np.asarray(volume)
    sp = np.asarray(spacing, dtype=np.float64)
    org = np.asarray(origin, dtype=np.float64)
    lo_w, hi_w = float(window[0]), float(window[1])
    edges = np.arange(lo_w, hi_w + 0.5 * PROFILE_BIN_MM, PROFILE_BIN_MM)
    count = np.zeros(len(edges) - 1)
    total = np.zeros(len(edges) - 1)
    verts = np.asarray(verts, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if vol.ndim != 3 or len(verts) == 0:
        return {"edges": edges, "count": count, "sum": total}
    reach = max(-lo_w, hi_w)
    pick = profile_picks(verts, faces, int(n_sample))[0] if pick is None else np.asarray(pick, dtype=np.int64)
    # the voxels of a box around each picked vertex, kept within 1.5 mm of its normal line
    half = np.ceil(reach / sp).astype(np.int64)
    off = np.asarray(index_offset, dtype=np.int64)
    base = np.rint((verts[pick] - org) / sp).astype(np.int64)
    vox = np.empty((len(pick) * int(np.prod(2 * half + 1)), 3), np.int64)
    n_vox = _profile_voxels(
        base, verts[pick], normals[pick], org, sp, half, off, np.array(vol.shape, np.int64), lo_w, hi_w, vox
    )
    vox = vox[:n_vox]  # (a voxel near two picked vertices counts twice: additive over picks)
    pts = org + (vox + off) * sp
    # the tree over the vertices within reach of these voxels only (a picked subset of a large
    # mesh, as the chunked workflow profiles it, would otherwise index every vertex each call)
    box_lo, box_hi = (pts.min(axis=0) - reach, pts.max(axis=0) + reach) if len(pts) else (0.0, -1.0)
    cand = np.flatnonzero(np.all((verts >= box_lo) & (verts <= box_hi), axis=1))
    dist, near = np.full(len(pts), np.inf), np.zeros(len(pts), np.int64)
    if len(cand):
        dist, near = _nearest_by_position(verts, cand, pts, reach)
    ok = np.isfinite(dist)
    d = np.einsum("ij,ij->i", pts[ok] - verts[near[ok]], normals[near[ok]])
    hu = vol[tuple(vox[ok].T)].astype(np.float64)
    b = np.floor((d - lo_w) / PROFILE_BIN_MM).astype(np.int64)
    keep = (b >= 0) & (b < len(count))
    count += np.bincount(b[keep], minlength=len(count))
    total += np.bincount(b[keep], hu[keep], minlength=len(count))
    return {"edges": edges, "count": count, "sum": total}


@njit(cache=True, nogil=True)
def _profile_voxels(base, pv, pn, org, sp, half, off, shape, lo_w, hi_w, out):
    # region indices of the voxels of the box around each pick (in the box's (z, y, x) order)
    # within the window along its normal and 1.5 mm of the normal line, inside the region, in
    # one pass without the (picks x box) temporaries. The dot products sum in (z, y, x) order:
    # numpy's einsum, used before, sums in an order set by the CPU's vector width, so a voxel
    # on the window's edge to the last bit could be decided either way; now it is the same on
    # every machine
    n = 0
    for i in range(base.shape[0]):
        for dz in range(-half[0], half[0] + 1):
            for dy in range(-half[1], half[1] + 1):
                for dx in range(-half[2], half[2] + 1):
                    z, y, x = base[i, 0] + dz, base[i, 1] + dy, base[i, 2] + dx
                    r0 = (org[0] + z * sp[0]) - pv[i, 0]
                    r1 = (org[1] + y * sp[1]) - pv[i, 1]
                    r2 = (org[2] + x * sp[2]) - pv[i, 2]
                    t = (r0 * pn[i, 0] + r1 * pn[i, 1]) + r2 * pn[i, 2]
                    lateral2 = ((r0 * r0 + r1 * r1) + r2 * r2) - t * t
                    z, y, x = z - off[0], y - off[1], x - off[2]
                    if (
                        t >= lo_w
                        and t < hi_w
                        and lateral2 <= 2.25
                        and 0 <= z < shape[0]
                        and 0 <= y < shape[1]
                        and 0 <= x < shape[2]
                    ):
                        out[n, 0], out[n, 1], out[n, 2] = z, y, x
                        n += 1
    return n


def _nearest_by_position(verts: np.ndarray, cand: np.ndarray, pts: np.ndarray, reach: float):
    """Distance to and index of the nearest of ``verts[cand]`` within ``reach`` of each point
    (inf, 0 when none). Voxel centres and marching-cubes vertices share a grid, so equal
    distances are common: a tie goes to the vertex first in (z, y, x) order, whatever the
    numbering or the set the tree was built on."""
    from scipy.spatial import cKDTree

    tree = cKDTree(verts[cand])
    # the two nearest first: a tie for the nearest (the second as near) is rare, and only the
    # tied points are asked again for eight (a third of the query's time)
    k = min(2, len(cand))
    dist, hit = tree.query(pts, k=k, distance_upper_bound=reach)
    dist, hit = dist.reshape(len(pts), k), hit.reshape(len(pts), k)
    near = np.where(hit[:, 0] < len(cand), cand[np.minimum(hit[:, 0], len(cand) - 1)], 0)
    if k == 2:
        tied = np.flatnonzero((hit[:, 1] < len(cand)) & (dist[:, 1] == dist[:, 0]))
        if len(tied):
            near[tied] = _nearest_tied(verts, cand, tree, pts[tied], reach)[1]
    return dist[:, 0], near


def _nearest_tied(verts, cand, tree, pts, reach):
    # of the (up to eight) nearest, the first in (z, y, x) order among the equally near
    k = min(8, len(cand))  # more ties than that at one voxel centre: not on a marching-cubes mesh
    dist, hit = tree.query(pts, k=k, distance_upper_bound=reach)
    dist, hit = dist.reshape(len(pts), k), hit.reshape(len(pts), k)
    found = hit < len(cand)  # (hit == len(cand): no vertex within reach, dist inf)
    pos = verts[cand[np.where(found, hit, 0)]]
    tie = found & (dist == dist[:, :1])
    for axis in range(3):  # among the tied, the smallest z, then y, then x
        coord = np.where(tie, pos[..., axis], np.inf)
        tie &= coord == coord.min(axis=1, keepdims=True)
    first = np.argmax(tie, axis=1)
    rows = np.arange(len(pts))
    return dist[:, 0], np.where(found[:, 0], cand[hit[rows, first] * found[rows, first]], 0)


def add_profiles(a: dict, b: dict) -> dict:
    """The sum of two :func:`edge_profile` results (same bins)."""
    if not np.array_equal(a["edges"], b["edges"]):
        raise ValueError("edge profiles with different bins cannot be added")
    return {"edges": a["edges"], "count": a["count"] + b["count"], "sum": a["sum"] + b["sum"]}


def psf_sigma(profile: dict, *, min_count: int = 20, tissue=TISSUE_SIDE) -> dict:
    """The PSF sigma (mm) that fits an :func:`edge_profile`.

    The mean HU per bin is fitted by ``A + C * Phi(-(d - d0) / sigma)`` (a blurred step of
    contrast C from tissue, d < 0, to air, d > 0), weighted by the bin counts. A mixture of
    edges of different contrasts but one sigma has the same form, so tissue that varies along
    the wall does not bias sigma. The tissue side is cut short (``tissue``, see
    :data:`TISSUE_SIDE`): a first fit on the whole profile gives sigma0, the second fits only
    ``d >= -clip(k * sigma0, lo, hi)``.

    Returns
    -------
    dict
        ``sigma_mm``, ``contrast_hu`` (C), ``offset_mm`` (d0), ``n_voxels``, ``tissue_mm`` (the
        tissue side fitted); sigma NaN when the profile has too few voxels or a fit fails.
    """
    edges = np.asarray(profile["edges"], dtype=np.float64)
    cnt = np.asarray(profile["count"], dtype=np.float64)
    tot = np.asarray(profile["sum"], dtype=np.float64)
    mid = 0.5 * (edges[:-1] + edges[1:])
    out = {"sigma_mm": np.nan, "contrast_hu": np.nan, "offset_mm": np.nan, "tissue_mm": np.nan}
    out["n_voxels"] = int(cnt.sum())
    first = _step_fit(mid, cnt, tot, min_count)
    if first is None:
        return out
    k, lo_mm, hi_mm = tissue
    side = float(np.clip(k * first[3], lo_mm, hi_mm))
    fit = _step_fit(mid, np.where(mid >= -side, cnt, 0.0), tot, min_count)
    if fit is not None:
        out.update(sigma_mm=float(fit[3]), contrast_hu=float(fit[1]), offset_mm=float(fit[2]), tissue_mm=side)
    return out


#: A measured sigma outside this range (mm) is not a CT's blur but a failed measurement (a
#: profile dominated by something that is not the wall's air-tissue step): CT point-spread
#: sigmas run from about 0.3 mm in-plane on sharp kernels to about 2 mm along z on 5 mm
#: slices.
SIGMA_RANGE_MM = (0.2, 2.5)


def applied_sigma(measured) -> tuple[float, str | None]:
    """The sigma ``adaptive-psf`` corrects for, from a :func:`psf_sigma` measurement.

    A finite sigma within :data:`SIGMA_RANGE_MM` is used as measured. Anything else (NaN: too
    few voxels or a fit that failed; out of range) gives 0, which leaves the estimator
    uncorrected (bitwise ``adaptive``), and the reason, so that one unmeasurable dataset is
    reported rather than lost.

    >>> applied_sigma(0.71)
    (0.71, None)
    >>> applied_sigma(float("nan"))[0]
    0.0
    >>> applied_sigma(4.0)[1]
    'PSF sigma 4 mm outside 0.2-2.5 mm: left uncorrected'
    """
    lo, hi = SIGMA_RANGE_MM
    s = float(measured) if measured is not None else float("nan")
    if not np.isfinite(s):
        return 0.0, "PSF sigma could not be measured from the CT: left uncorrected"
    if not lo <= s <= hi:
        return 0.0, f"PSF sigma {s:.3g} mm outside {lo:g}-{hi:g} mm: left uncorrected"
    return s, None


def _step_fit(mid, cnt, tot, min_count):
    """(A, C, d0, sigma) of the robust step fit of :func:`psf_sigma` on the bins with at least
    ``min_count`` voxels; None when fewer than 20 bins or the fit fails."""
    from scipy import optimize, special

    ok = cnt >= min_count
    if ok.sum() < 20:
        return None
    d, y, w = mid[ok], tot[ok] / cnt[ok], np.sqrt(cnt[ok])
    hi, lo = float(np.median(y[d < d.min() + 0.5])), float(np.median(y[d > d.max() - 0.5]))

    def resid(p):
        A, C, d0, s = p
        return w * (A + C * 0.5 * special.erfc((d - d0) / (np.sqrt(2.0) * s)) - y)

    try:
        fit = optimize.least_squares(
            resid,
            [lo, hi - lo, 0.0, 0.7],
            bounds=([-np.inf, 0.0, -1.0, 0.05], [np.inf, np.inf, 1.0, 3.0]),
            loss="soft_l1",
            f_scale=float(np.median(w)) * 20.0,
        )
    except ValueError:
        return None
    return fit.x if fit.success else None
