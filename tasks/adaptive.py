"""The project's own curvature estimator: a normal-field fit with a per-vertex adaptive radius.

At a seed vertex ``p0`` with unit normal ``n0`` (into the lumen) and tangent frame ``(e1, e2)``,
every neighbour ``i`` gives its tangent offset ``(u_i, v_i) = ((p_i - p0).e1, (p_i - p0).e2)``
and the tangent components of its normal ``(alpha_i, beta_i) = (n_i.e1, n_i.e2)``. The normal
of a surface turns with the shape operator S (the Weingarten map): to first order

    alpha_i = alpha0 - (a u_i + b v_i),    beta_i = beta0 - (b u_i + c v_i),

with ``S = [[a, b], [b, c]]`` in the lumen convention (curvature > 0 where the surface bends
toward the normal). ``a, b, c`` and the two intercepts are fitted by Gaussian-weighted least
squares (sigma = 0.75 r, cut at pseudo-geodesic distance r); the principal curvatures are the
eigenvalues of S. The intercepts keep the seed's own normal error out of the slope.

Why normals: the model has no bias on spheres and cylinders at any radius, since there
``n(p)`` is exactly linear in ``p`` (``n = (c - p) / R``, or the same with the axis component
removed), whereas a height fit of fixed degree is biased by O((r/R)^2). Curvature that varies
over the patch (a polyp cap meeting the wall, a fold crest) still biases a large patch, hence
the adaptive radius: a first pass at ``r0`` with the CT normals measures ``|k|max``, and the
final patch has ``r = clip(c / |k|max, r_min, r_max)``, about ``c`` radians of arc on the most
curved direction.

Two normal fields are fitted at once: the CT-gradient normals (``tasks.surface``) and the
mesh's own vertex normals. The CT normals have an orientation-dependent error of about 2
degrees that costs 10 % of H on a weakly curved wall; the mesh normals are poor where few
vertices sample a strong curvature (a thin fold across 1.5 mm slices). The fit blends from the
first to the second as the patch radius grows from 0.8 to 1.4 times the local edge length,
except on a crest sharper than 0.7 mm^-1 sampled by edges of at most 1.05 mm (a thin fold on a
fine mesh), where the CT normals are smoothed across the fold and the mesh normals are used.
On a ridge (a fold crest: |k|max >= 0.5 mm^-1, |k|min <= 0.25 |k|max) the patch is an
ellipse stretched along the crest, where the curvature hardly varies: c radians of arc in
both principal directions, up to r_fine. Where that patch is narrower than 1.3 times the
mesh's own sampling and that sampling is coarse (longest edges over 1.1 mm: a crest of radius
under about 2 mm across slices of 1-2 mm, which a patch that small sees as one or two rows of
vertices), neither normal field can be fitted across the crest; there the shape operator is
the normal-cycle curvature measure of the mesh in a 1.5 mm ball (Cohen-Steiner & Morvan): the
turning of the faces across the edges in the ball over the faces' area, an integral of the
crest's total turning that no row sampling biases (unless the ball reads the crest wider than
2 mm, which the fits read well).

Patches up to ``r_fine`` = 5 mm are fitted on the vertices; larger ones on the cells of a fixed
1.9 mm grid that keep the exact vertex sums of the fit (only the weight is taken at the cell
centroid), 3-4x fewer samples, one search per cell. Only samples whose normal is within 90
degrees of the seed's enter a fit (never the far side of a thin fold); an ill-conditioned fit
grows its radius by 1.5x. Every step is a function of the geometry, never of the vertex
numbering. docs/curvature.md has the measurements behind each choice.

With ``psf_sigma`` (the estimator ``adaptive-psf``) the shape operators are corrected for the
scanner's blur, which moves the CT's iso-surface toward its centres of curvature
(``tasks.psf``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .patch import _as_points, local_frames

__all__ = [
    "ADAPTIVE_DEFAULTS",
    "CoarseCells",
    "adaptive_blur_terms",
    "adaptive_curvature",
    "corrected_curvature",
    "normal_fit_curvature",
    "oriented_mesh_normals",
    "coarse_cells",
    "reach_mm",
    "vertex_reach_mm",
]

#: Defaults of :func:`adaptive_curvature` (mm, dimensionless c); docs/curvature.md says how
#: they were chosen.
EDGE_DISC_MM = 2.0  # radius of the disc whose longest mesh edge sets the normal blend's scale

BLOCK_SIZE = 16384  # seeds per block of the fits (bounds memory; results do not depend on it)

#: e^(-1/2) / n!, n = 0..14: the Taylor coefficients of e^x about x = -1/2 (:func:`_exp_unit`).
_EXP_TAYLOR = (
    0.6065306597126334,
    0.6065306597126334,
    0.3032653298563167,
    0.10108844328543891,
    0.025272110821359727,
    0.005054422164271945,
    0.0008424036940453242,
    0.00012034338486361774,
    1.5042923107952217e-05,
    1.6714359008835797e-06,
    1.6714359008835798e-07,
    1.5194871826214363e-08,
    1.2662393188511967e-09,
    9.740302452701514e-11,
    6.957358894786796e-12,
)


@njit(inline="always")
def _exp_unit(x):
    """e^x for -1 <= x <= 0 within 1 ulp of the C library's (the fits' Gaussian weights).

    A degree-14 Taylor polynomial about -1/2 (the remainder is under 4e-17 relative there) in
    plain multiplies and adds: the same bits on every machine and C library, and a loop of it
    compiles to vector instructions, which a call to ``exp`` never does (the calls were 13 %
    of the estimator's time; the loop is 4.4x faster, BENCHMARKS.md)."""
    t = x + 0.5
    p = _EXP_TAYLOR[14]
    for k in range(13, -1, -1):  # (a loop over a constant tuple: unrolled by the compiler)
        p = p * t + _EXP_TAYLOR[k]
    return p


@njit(inline="always")
def _gaussian_weights(x, n, wide):
    """x[:n] = e^x[:n] in place: :func:`_exp_unit` (one vector loop) unless ``wide`` (a
    ``sigma_frac`` under 1/sqrt(2) puts the arguments below -1: the C library's ``exp``)."""
    if wide:
        for k in range(n):
            x[k] = np.exp(x[k])
    else:
        for k in range(n):
            x[k] = _exp_unit(x[k])


ADAPTIVE_DEFAULTS = {
    "r0": 3.0,
    "c": 0.8,
    "r_min": 1.0,
    "r_max": 10.0,
    "r_fine": 5.0,
    "cell_mm": 1.9,
    "sigma_frac": 0.75,
    "blend": (0.8, 1.4),
    "thin": (0.7, 1.05),
    "crest": (0.5, 0.25),
    "crest_ball": (1.3, 1.1, 1.5, 2.0),
}


@njit(cache=True, nogil=True)
def _solve_s(cuu, cuv, cvv, cau, cav, cbu, cbv, det):
    """(a, b, c) of the normal equations
    [cuu, cuv, 0; cuv, cuu + cvv, cuv; 0, cuv, cvv] x = -[cau, cav + cbu, cbv] (Cramer)."""
    r1 = -cau
    r2 = -(cav + cbu)
    r3 = -cbv
    a = (r1 * ((cuu + cvv) * cvv - cuv * cuv) - cuv * (r2 * cvv - cuv * r3)) / det
    b = (cuu * (r2 * cvv - cuv * r3) - r1 * (cuv * cvv)) / det
    c = (cuu * ((cuu + cvv) * r3 - cuv * r2) - cuv * (cuv * r3) + r1 * (cuv * cuv)) / det
    return a, b, c


@njit(inline="always")
def _normal_sums(w, u, v, al, be, n):
    """Sums over the first n samples of w al, w be, w u al, w v al, w u be, w v be."""
    sa = sb = sau = sav = sbu = sbv = 0.0
    for k in range(n):
        wa, wb = w[k] * al[k], w[k] * be[k]
        sa += wa
        sb += wb
        sau += (w[k] * u[k]) * al[k]
        sav += (w[k] * v[k]) * al[k]
        sbu += (w[k] * u[k]) * be[k]
        sbv += (w[k] * v[k]) * be[k]
    return sa, sb, sau, sav, sbu, sbv


# one function on purpose: a single loop nest that numba JIT-compiles as one unit
@njit(cache=True, nogil=True)
def _normal_fit_kernel(
    verts,
    normals,
    normals2,
    e1,
    e2,
    seeds,
    indptr,
    indices,
    distance,
    radius,
    r_cap,
    sigma_frac,
    both,
    along,
    stretch,
    out,
    used,
):
    """Per seed: weighted LS of the tangent normal components of two normal fields at once.

    (Long because it is one compiled loop per seed. A seed's samples are gathered first,
    their Gaussian weights are then one vector loop (:func:`_gaussian_weights`), and the
    sums of both fits follow in the samples' order.)

    out[i] = (a, b, c) from ``normals``, (a, b, c) from ``normals2``, n_used. radius[i] is the
    patch radius; where the 3x3 system is singular (or fewer than 4 samples) the radius grows
    by 1.5x up to r_cap. used[i] is the radius finally used (NaN: none). The graph test
    (sample normal within 90 degrees of the seed's) uses ``normals``. Without ``both`` the
    second field is skipped (out[i, 3:6] is then meaningless). Where stretch[i] > 1 the patch
    is an ellipse: its axis along the tangent direction along[i] = (p, q) (in the (e1, e2)
    frame) is stretch[i] times longer (a crest: docs/curvature.md).
    """
    # the samples of one attempt, gathered first so that their weights are one vector loop
    L = 0
    for i in range(seeds.shape[0]):
        L = max(L, indptr[i + 1] - indptr[i])
    U, V, W = np.empty(L), np.empty(L), np.empty(L)
    A1, B1, A2, B2 = np.empty(L), np.empty(L), np.empty(L), np.empty(L)
    wide = 1.0 / (2.0 * sigma_frac * sigma_frac) > 1.0  # (the weights' arguments reach -1/(2 sf^2))
    for i in range(seeds.shape[0]):
        s = seeds[i]
        n0z, n0y, n0x = normals[s, 0], normals[s, 1], normals[s, 2]
        f1z, f1y, f1x = e1[i, 0], e1[i, 1], e1[i, 2]
        f2z, f2y, f2x = e2[i, 0], e2[i, 1], e2[i, 2]
        r = radius[i]
        st = stretch[i]
        pa_, qa_ = along[i, 0], along[i, 1]
        shrink = 1.0 - 1.0 / (st * st) if st > 1.0 else 0.0
        for q in range(7):
            out[i, q] = np.nan
        out[i, 6] = 0.0
        used[i] = np.nan
        if not (r > 0.0):
            continue  # not asked for
        while True:
            inv2 = 1.0 / (2.0 * (sigma_frac * r) ** 2)
            reach = r * st if st > 1.0 else r
            n = 0
            for k in range(indptr[i], indptr[i + 1]):
                d = distance[k]
                if d >= reach:
                    continue
                q = indices[k]
                nz, ny, nx = normals[q, 0], normals[q, 1], normals[q, 2]
                if nz * n0z + ny * n0y + nx * n0x <= 0.0:
                    continue  # not a graph over the tangent plane: the far side of a fold
                dz = verts[q, 0] - verts[s, 0]
                dy = verts[q, 1] - verts[s, 1]
                dx = verts[q, 2] - verts[s, 2]
                u = dz * f1z + dy * f1y + dx * f1x
                v = dz * f2z + dy * f2y + dx * f2x
                if st > 1.0:
                    # elliptical patch: the offset along the crest counts 1/stretch of its length
                    # (Euclidean: the pseudo-geodesic distance overestimates a long offset
                    # along the crest, and subtracting t^2 would hand that error to the
                    # offset across it)
                    t = pa_ * u + qa_ * v
                    d2 = max(dz * dz + dy * dy + dx * dx - shrink * t * t, 0.0)
                    if d2 >= r * r:
                        continue
                    W[n] = -d2 * inv2
                else:
                    W[n] = -d * d * inv2
                U[n], V[n] = u, v
                A1[n] = nz * f1z + ny * f1y + nx * f1x
                B1[n] = nz * f2z + ny * f2y + nx * f2x
                if both:
                    mz, my, mx = normals2[q, 0], normals2[q, 1], normals2[q, 2]
                    A2[n] = mz * f1z + my * f1y + mx * f1x
                    B2[n] = mz * f2z + my * f2y + mx * f2x
                n += 1
            _gaussian_weights(W, n, wide)
            sw = su = sv = suu = suv = svv = 0.0
            for k in range(n):  # the sums in the samples' order
                w, u, v = W[k], U[k], V[k]
                sw += w
                su += w * u
                sv += w * v
                suu += w * u * u
                suv += w * u * v
                svv += w * v * v
            sa, sb, sau, sav, sbu, sbv = _normal_sums(W, U, V, A1, B1, n)
            ta = tb = tau = tav = tbu = tbv = 0.0
            if both:
                ta, tb, tau, tav, tbu, tbv = _normal_sums(W, U, V, A2, B2, n)
            ok = False
            if n >= 4 and sw > 0.0:
                # the intercepts alpha0, beta0 eliminated by weighted centring
                mu = su / sw
                mv = sv / sw
                cuu = suu - sw * mu * mu
                cuv = suv - sw * mu * mv
                cvv = svv - sw * mv * mv
                det = cuu * ((cuu + cvv) * cvv - cuv * cuv) - cuv * (cuv * cvv)
                scale = (cuu + cvv) ** 3
                if scale > 0.0 and det > 1e-6 * scale:
                    a, b, c = _solve_s(
                        cuu, cuv, cvv, sau - sa * mu, sav - sa * mv, sbu - sb * mu, sbv - sb * mv, det
                    )
                    out[i, 0] = a
                    out[i, 1] = b
                    out[i, 2] = c
                    a, b, c = _solve_s(
                        cuu, cuv, cvv, tau - ta * mu, tav - ta * mv, tbu - tb * mu, tbv - tb * mv, det
                    )
                    out[i, 3] = a
                    out[i, 4] = b
                    out[i, 5] = c
                    out[i, 6] = n
                    used[i] = r
                    ok = True
            if ok or r >= r_cap:
                break
            r = min(1.5 * r, r_cap)


def _principal(a, b, c):
    H = 0.5 * (a + c)
    K = a * c - b * b
    d = np.sqrt(np.maximum(H * H - K, 0.0))
    return H + d, H - d, H, K


def _kmax(out):
    """Largest |principal curvature| of the first normal field's fits (NaN: no fit)."""
    k1, k2, _, _ = _principal(out[:, 0], out[:, 1], out[:, 2])
    return np.maximum(np.abs(k1), np.abs(k2))


def _radius(kmax, c, r_min, r_max):
    """The second-pass radius clip(c / |k|max, r_min, r_max); r_max where there is no first pass."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.clip(c / kmax, r_min, r_max)
    return np.where(np.isfinite(r), r, r_max)


def _fit(verts, normals, normals2, nbhd, radius, cap, sigma_frac, along=None, stretch=None):
    # normals2 None: the first field only (the first pass needs no mesh normals)
    seeds = np.asarray(nbhd.seeds, dtype=np.int64)
    S = len(seeds)
    if stretch is None:
        along, stretch = np.zeros((S, 2)), np.ones(S)
    out = np.empty((S, 7))
    used = np.empty(S)
    if S:
        nn = normals[seeds]
        nn = nn / np.linalg.norm(nn, axis=1, keepdims=True)
        e1, e2 = local_frames(nn)
        _normal_fit_kernel(
            verts,
            normals,
            normals if normals2 is None else normals2,
            np.ascontiguousarray(e1),
            np.ascontiguousarray(e2),
            seeds,
            np.asarray(nbhd.indptr, dtype=np.int64),
            np.asarray(nbhd.indices, dtype=np.int64),
            np.asarray(nbhd.distance, dtype=np.float64),
            radius,
            float(cap),
            float(sigma_frac),
            normals2 is not None,
            np.ascontiguousarray(along, dtype=np.float64),
            np.ascontiguousarray(stretch, dtype=np.float64),
            out,
            used,
        )
    return out, used


def normal_fit_curvature(verts, normals, nbhd, *, radius_mm, r_cap=None, sigma_frac=0.75):
    """Curvature from a Gaussian-weighted fit of the normal field on given neighbourhoods.

    Parameters
    ----------
    verts, normals : (V, 3) array
        Vertices (mm, z/y/x) and unit normals into the lumen.
    nbhd : Neighbourhoods
        From ``tasks.neighbourhood`` (vertex ids and distances per seed), at least ``r_cap``.
    radius_mm : float or (S,) array
        Patch radius per seed (samples with distance < r).
    r_cap : float, optional
        Largest radius an ill-conditioned fit may grow to; default ``max(radius_mm)``.
    sigma_frac : float
        Gaussian weight sigma as a fraction of the radius.

    Returns
    -------
    dict of (S,) arrays
        ``k1, k2, H, K`` (mm^-1, lumen convention, k1 >= k2), ``radius`` (mm actually used,
        NaN where no fit), ``n_samples`` and ``seeds``.
    """
    verts = _as_points(verts, "verts")
    normals = _as_points(normals, "normals")
    if normals.shape != verts.shape:
        raise ValueError(f"normals shape {normals.shape} does not match verts {verts.shape}")
    S = len(nbhd.seeds)
    radius = np.broadcast_to(np.asarray(radius_mm, dtype=np.float64), (S,)).copy()
    if S and not np.all(radius > 0):  # (NaN too: the kernel reads NaN as "skip")
        raise ValueError("radius_mm must be > 0")
    cap = float(np.max(radius)) if r_cap is None and S else float(r_cap or 1.0)
    out, used = _fit(verts, normals, None, nbhd, radius, cap, sigma_frac)
    k1, k2, H, K = _principal(out[:, 0], out[:, 1], out[:, 2])
    return {
        "k1": k1,
        "k2": k2,
        "H": H,
        "K": K,
        "radius": used,
        "n_samples": out[:, 6].astype(np.int64),
        "seeds": np.asarray(nbhd.seeds, dtype=np.int64),
    }


def oriented_mesh_normals(verts, faces, normals):
    """Area-weighted mesh vertex normals, each flipped to agree with ``normals`` (V, 3), float64.

    Where a vertex has no face (or a zero one), ``normals`` is kept.
    """
    # float64 and C-ordered: the compiled loops below read them unchecked
    verts = np.ascontiguousarray(_as_points(verts, "verts"))
    normals = np.ascontiguousarray(_as_points(normals, "normals"))
    if normals.shape != verts.shape:
        raise ValueError(f"normals shape {normals.shape} does not match verts {verts.shape}")
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError("faces refer to vertices outside verts")
    out = np.zeros_like(verts)
    _face_normal_sum(verts, np.ascontiguousarray(faces, dtype=np.int64), out)
    _unit_oriented(out, normals)
    return out


@njit(cache=True, nogil=True)
def _unit_oriented(out, normals):
    # each row divided by its norm (a zero row: ``normals``'s), then turned to agree with
    # ``normals``: numpy's norm, division and three-term dot in their order, in one pass
    for i in range(out.shape[0]):
        z, y, x = out[i, 0], out[i, 1], out[i, 2]
        norm = np.sqrt((z * z + y * y) + x * x)
        if norm > 0:
            z, y, x = z / norm, y / norm, x / norm
        else:
            z, y, x = normals[i, 0], normals[i, 1], normals[i, 2]
        if (z * normals[i, 0] + y * normals[i, 1]) + x * normals[i, 2] < 0:
            z, y, x = -z, -y, -x
        out[i, 0], out[i, 1], out[i, 2] = z, y, x


@njit(cache=True, nogil=True)
def _face_normal_sum(verts, faces, out):
    # the same area-weighted sum as tasks.surface.mesh_vertex_normals, 3x faster than np.add.at
    for t in range(faces.shape[0]):
        a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
        uz = verts[b, 0] - verts[a, 0]
        uy = verts[b, 1] - verts[a, 1]
        ux = verts[b, 2] - verts[a, 2]
        wz = verts[c, 0] - verts[a, 0]
        wy = verts[c, 1] - verts[a, 1]
        wx = verts[c, 2] - verts[a, 2]
        # numpy's cross of the stored (z, y, x) components, as mesh_vertex_normals computes it
        cz = uy * wx - ux * wy
        cy = ux * wz - uz * wx
        cx = uz * wy - uy * wz
        for v in (a, b, c):
            out[v, 0] += cz
            out[v, 1] += cy
            out[v, 2] += cx


@njit(cache=True, nogil=True)
def _cell_moments(G, P, indptr, indices, j, o, lim2, cc, agg, cg):
    """The cells of neighbourhood row ``j`` closer than sqrt(lim2) to the point ``o`` (and not
    cancelled, N > 0), as rows of G (R, 22): their exact sums about ``o`` (N, N d, sum n,
    Q + N d d^T (6), R + d (sum n)^T (9, row-major), d = centroid - o), and as columns of
    P (6, R): centroid and unit CT normal (contiguous rows for the weights' vector loop).
    Returns R."""
    R = 0
    for k in range(indptr[j], indptr[j + 1]):
        q = indices[k]
        N = agg[q, 0]
        dz = cc[q, 0] - o[0]
        dy = cc[q, 1] - o[1]
        dx = cc[q, 2] - o[2]
        if N <= 0.0 or dz * dz + dy * dy + dx * dx >= lim2:
            continue
        d = (dz, dy, dx)
        g = G[R]
        g[0] = N
        for a in range(3):
            g[1 + a] = N * d[a]
            g[4 + a] = agg[q, 1 + a]
        t = 7
        for a in range(3):
            for b in range(a, 3):
                g[t] = agg[q, t - 3] + N * d[a] * d[b]
                t += 1
        for a in range(3):
            for b in range(3):
                g[13 + 3 * a + b] = agg[q, 10 + 3 * a + b] + d[a] * agg[q, 1 + b]
        for a in range(3):
            P[a, R] = cc[q, a]
            P[3 + a, R] = cg[q, a]
        R += 1
    return R


@njit(cache=True, nogil=True)
def _shifted_solve(M, ez, ey, ex, f, g):
    """(a, b, c) of the fit from the moments M (22,) about a point o, for a seed at
    o + (ez, ey, ex) with tangent frame (f, g); NaN where the fit is ill-conditioned."""
    sw = M[0]
    # sum w N (c - s) with c - s = (c - o) - e
    m1, m2, m3 = M[1] - sw * ez, M[2] - sw * ey, M[3] - sw * ex
    # sum w [Q + N (c - s)(c - s)^T]
    p00 = M[7] - 2.0 * M[1] * ez + sw * ez * ez
    p01 = M[8] - M[1] * ey - ez * M[2] + sw * ez * ey
    p02 = M[9] - M[1] * ex - ez * M[3] + sw * ez * ex
    p11 = M[10] - 2.0 * M[2] * ey + sw * ey * ey
    p12 = M[11] - M[2] * ex - ey * M[3] + sw * ey * ex
    p22 = M[12] - 2.0 * M[3] * ex + sw * ex * ex
    # sum w [R + (c - s) (sum n)^T]
    n0, n1, n2 = M[4], M[5], M[6]
    x00, x01, x02 = M[13] - ez * n0, M[14] - ez * n1, M[15] - ez * n2
    x10, x11, x12 = M[16] - ey * n0, M[17] - ey * n1, M[18] - ey * n2
    x20, x21, x22 = M[19] - ex * n0, M[20] - ex * n1, M[21] - ex * n2

    def quad(a, b):  # a^T P b
        return (
            a[0] * (p00 * b[0] + p01 * b[1] + p02 * b[2])
            + a[1] * (p01 * b[0] + p11 * b[1] + p12 * b[2])
            + a[2] * (p02 * b[0] + p12 * b[1] + p22 * b[2])
        )

    def cross(a, b):  # a^T X b
        return (
            a[0] * (x00 * b[0] + x01 * b[1] + x02 * b[2])
            + a[1] * (x10 * b[0] + x11 * b[1] + x12 * b[2])
            + a[2] * (x20 * b[0] + x21 * b[1] + x22 * b[2])
        )

    su = m1 * f[0] + m2 * f[1] + m3 * f[2]
    sv = m1 * g[0] + m2 * g[1] + m3 * g[2]
    sa = n0 * f[0] + n1 * f[1] + n2 * f[2]
    sb = n0 * g[0] + n1 * g[1] + n2 * g[2]
    mu, mv = su / sw, sv / sw
    cuu = quad(f, f) - sw * mu * mu
    cuv = quad(f, g) - sw * mu * mv
    cvv = quad(g, g) - sw * mv * mv
    det = cuu * ((cuu + cvv) * cvv - cuv * cuv) - cuv * (cuv * cvv)
    scale = (cuu + cvv) ** 3
    if not (scale > 0.0 and det > 1e-6 * scale):
        return np.nan, np.nan, np.nan
    # sum u alpha, v alpha, u beta, v beta
    sau, sav, sbu, sbv = cross(f, f), cross(g, f), cross(f, g), cross(g, g)
    return _solve_s(cuu, cuv, cvv, sau - sa * mu, sav - sa * mv, sbu - sb * mu, sbv - sb * mv, det)


@njit(cache=True, nogil=True)
def _cell_fit_kernel(pos, nrm, e1, e2, row, own, indptr, indices, cc, agg, cg, radius, sigma_frac, out):
    """Coarse-level fits of the seeds (position pos[i], normal nrm[i]) on the cells of
    neighbourhood row[i] (seeds of one row contiguous; ``own[j]``: the cell whose search is
    row j). out[i] = (a, b, c, n_cells).

    Each cell q holds exact sums over its vertices, relative to its centroid cc[q]:
    agg[q] = (N, sum n (3), sum (p-c)(p-c)^T (zz, zy, zx, yy, yx, xx), sum (p-c) n^T (3x3,
    row-major)). A cell enters a seed's fit when its centroid is closer than radius[i] and its
    CT normal cg[q] is within 90 degrees of the seed's (N = 0 marks a cell whose normals
    cancel: both sides of a thin fold), with the Gaussian weight taken at the centroid. The
    vertex-level sums of the fit are then linear in the cells' sums about any point: the
    seeds of one row share their cells' sums about the row's own centroid, each seed's
    weighted sums are one matrix product for the whole group (weights x sums), and each seed
    shifts them to itself (:func:`_shifted_solve`). The same sums as one loop per seed and
    cell, to rounding (H within 3e-16 mm^-1 on a paper-scale colon), at 0.6 of the cost; a
    seed's result depends on the other seeds of its group only through that rounding.
    """
    S = pos.shape[0]
    G = np.empty((0, 22))
    P = np.empty((6, 0))
    take = np.empty(0)
    wide = 1.0 / (2.0 * sigma_frac * sigma_frac) > 1.0  # (as in _normal_fit_kernel)
    o = np.empty(3)
    i0 = 0
    while i0 < S:
        j = row[i0]
        i1 = i0
        while i1 < S and row[i1] == j:
            i1 += 1
        o[:] = cc[own[j]]
        # cells no seed of the group can reach: farther from o than its largest radius
        # plus its farthest seed
        lim = 0.0
        for i in range(i0, i1):
            e = np.sqrt((pos[i, 0] - o[0]) ** 2 + (pos[i, 1] - o[1]) ** 2 + (pos[i, 2] - o[2]) ** 2)
            lim = max(lim, (radius[i] + e) * (1.0 + 1e-12))  # (slack for rounding)
        n_row = indptr[j + 1] - indptr[j]
        if G.shape[0] < n_row:
            G = np.empty((n_row, 22))
            P = np.empty((6, n_row))
            take = np.empty(n_row)
        R = _cell_moments(G, P, indptr, indices, j, o, lim * lim, cc, agg, cg)
        W = np.empty((i1 - i0, R))
        for i in range(i0, i1):
            r = radius[i]
            inv2 = 1.0 / (2.0 * (sigma_frac * r) ** 2)
            pz, py, px = pos[i, 0], pos[i, 1], pos[i, 2]
            nz, ny, nx = nrm[i, 0], nrm[i, 1], nrm[i, 2]
            w = W[i - i0]
            cnt = 0
            # without branches, so that the loops run on vector registers: the weight's
            # argument (0 for a cell left out) and a 0/1 mask, then the weights masked
            for k in range(R):
                dz, dy, dx = P[0, k] - pz, P[1, k] - py, P[2, k] - px
                d2 = dz * dz + dy * dy + dx * dx
                ok = (d2 < r * r) & (P[3, k] * nz + P[4, k] * ny + P[5, k] * nx > 0.0)
                w[k] = -d2 * inv2 if ok else 0.0
                take[k] = 1.0 if ok else 0.0
                cnt += 1 if ok else 0
            _gaussian_weights(w, R, wide)
            for k in range(R):
                w[k] *= take[k]
            out[i, 3] = cnt
        M = np.dot(W, np.ascontiguousarray(G[:R]))  # (seeds, 22): BLAS, the costly part
        for i in range(i0, i1):
            out[i, 0] = out[i, 1] = out[i, 2] = np.nan
            if out[i, 3] < 4 or not (M[i - i0, 0] > 0.0):
                continue
            a, b, c = _shifted_solve(
                M[i - i0], pos[i, 0] - o[0], pos[i, 1] - o[1], pos[i, 2] - o[2], e1[i], e2[i]
            )
            out[i, 0], out[i, 1], out[i, 2] = a, b, c
        i0 = i1


def reach_mm(
    r_max: float = ADAPTIVE_DEFAULTS["r_max"], cell_mm: float = ADAPTIVE_DEFAULTS["cell_mm"]
) -> float:
    """How far (mm) from a seed :func:`adaptive_curvature` reads the mesh: the halo a chunk needs.

    A seed is within ``sqrt(3) h`` of its cell's centroid, the cell search reaches
    ``r_max + sqrt(3) h`` from there, and each cell found extends ``sqrt(3) h`` around its
    centroid: ``r_max + 3 sqrt(3) h``. Every cell that can enter a seed's fit then has all its
    vertices in the chunk, so chunked and whole-mesh results agree.
    """
    return float(r_max + 3.0 * np.sqrt(3.0) * cell_mm)


def vertex_reach_mm(r_fine: float = ADAPTIVE_DEFAULTS["r_fine"], *, psf: bool = False) -> float:
    """How far (mm) from a seed :func:`adaptive_curvature` reads the mesh's vertices when its
    coarse cells are given (:func:`coarse_cells` of the whole mesh): the halo a chunk needs then.

    The vertex level searches at most ``r_fine`` around a seed (the first pass, its retry, the
    edge disc, the crest ellipse and the fine fit; a pseudo-geodesic distance is never shorter
    than the straight one); the PSF correction (``psf``) runs the estimator again on every
    vertex of the seeds' kept ``r_fine`` neighbourhoods, which reads ``r_fine`` further. The
    coarse fit reads only the seeds and the cells.
    """
    return float(r_fine) * (2.0 if psf else 1.0)


class CoarseCells:
    """The coarse level of :func:`adaptive_curvature` on one mesh (:func:`coarse_cells`).

    Made once on a whole mesh and handed to each mesh chunk (:meth:`of`, with the chunk's
    global vertex ids), a chunk's halo need only cover :func:`vertex_reach_mm` instead of
    :func:`reach_mm`: a chunk then neither holds nor sums the vertices of the cells its seeds
    read beyond that. Its results are bit for bit those of a chunk with the wider halo that
    made its own cells (the cells are the same), and so the whole mesh's to float rounding
    (the coarse fit sums the seeds a cell shares in one product). Read-only.
    """

    __slots__ = ("cell_mm", "graph", "parts")

    def __init__(self, cell_mm: float, parts: tuple, graph=None):
        from .neighbourhood import prepare_graph

        self.cell_mm = float(cell_mm)
        # (cell (V,) per vertex, centroids, aggregates, unit CT normals, indptr, indices)
        self.parts = parts
        # the cell graph prepared for the searches once, not once per chunk and call
        self.graph = prepare_graph(parts[1], parts[4], parts[5]) if graph is None else graph

    @property
    def n_vertices(self) -> int:
        return len(self.parts[0])

    def of(self, vertex_ids) -> CoarseCells:
        """The same cells seen from a submesh whose vertex ``j`` is this mesh's ``vertex_ids[j]``."""
        ids = np.asarray(vertex_ids, dtype=np.int64)
        cell = self.parts[0]
        if ids.ndim != 1 or (ids.size and (ids.min() < 0 or ids.max() >= len(cell))):
            raise ValueError(f"vertex_ids must be ids of this mesh's {len(cell)} vertices")
        return CoarseCells(self.cell_mm, (np.ascontiguousarray(cell[ids]), *self.parts[1:]), self.graph)

    def __reduce__(self):  # (pickled to the workers of a cluster; __slots__ has no __dict__)
        return (CoarseCells, (self.cell_mm, self.parts, self.graph))


def coarse_cells(verts, normals, faces, *, cell_mm=ADAPTIVE_DEFAULTS["cell_mm"]) -> CoarseCells:
    """The coarse cells :func:`adaptive_curvature` fits its wide patches on, for a whole mesh.

    Takes :func:`adaptive_curvature`'s ``verts, normals, faces`` and ``cell_mm``; returns a
    :class:`CoarseCells` to pass as its ``cells`` (or a chunk's :meth:`CoarseCells.of`), the
    same cells it makes itself from the mesh's adjacency when given the same ``faces`` (cells
    are joined where a face's side joins their vertices: the adjacency's edges). The
    distributed workflow makes it once per dataset.
    """
    verts = _as_points(verts, "verts")
    normals = _as_points(normals, "normals")
    if normals.shape != verts.shape:
        raise ValueError(f"normals shape {normals.shape} does not match verts {verts.shape}")
    if not (np.isfinite(cell_mm) and cell_mm > 0):
        raise ValueError(f"cell_mm must be a positive number, got {cell_mm!r}")
    faces = np.asarray(faces)
    if faces.size and not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got {faces.dtype}")
    mesh_n = oriented_mesh_normals(verts, faces, normals)  # (checks the faces' shape and range)
    cell, C, cc, agg, cg = _cell_level(verts, mesh_n, normals, float(cell_mm))
    # from the faces: the whole mesh's adjacency would be built for this alone
    cptr, cidx = _cell_graph_of_faces(cell, C, np.ascontiguousarray(faces, dtype=np.int64))
    return CoarseCells(cell_mm, (cell, cc, agg, cg, cptr, cidx))


def _coarse_cells(verts, indptr, indices, mesh_n, ct_n, h):
    """Cells of a global grid of spacing h holding mesh vertices, as a coarse graph.

    Returns (cell (V,) cell id per vertex, centroids (C, 3), aggregates (C, 19) as read by
    ``_cell_moments`` (N = 0 where the mesh or CT normals of the cell cancel to less than
    half: a cell holding both sides of a thin fold), unit CT normals (C, 3), indptr, indices).
    Cell ids are in lexicographic order of the grid index, so they do not depend on the
    vertex numbering; the grid is fixed in space, so a chunk with a wide enough halo has the
    same cells around its own vertices.
    """
    cell, C, cc, agg, cg = _cell_level(verts, mesh_n, ct_n, h)
    cptr, cidx = _cell_graph(cell, C, indptr, indices)
    return cell, cc, agg, cg, cptr, cidx


def _cell_level(verts, mesh_n, ct_n, h):
    """The cells without their graph: (cell, C, centroids, aggregates, unit CT normals)."""
    verts, mesh_n, ct_n = (np.ascontiguousarray(a, dtype=np.float64) for a in (verts, mesh_n, ct_n))
    _, cell = np.unique(_cell_keys(verts, float(h)), return_inverse=True)
    cell = np.ascontiguousarray(cell.ravel(), dtype=np.int64)
    C = int(cell.max()) + 1 if len(cell) else 0
    cnt, cc, sn, sg, Q, R = _cell_sums(cell, C, verts, mesh_n, ct_n)
    ok = (np.linalg.norm(sn, axis=1) > 0.5 * cnt) & (np.linalg.norm(sg, axis=1) > 0.5 * cnt)
    agg = np.column_stack([np.where(ok, cnt, 0.0), sn, *Q, *R])
    cg = sg / np.maximum(np.linalg.norm(sg, axis=1), 1e-300)[:, None]
    return cell, C, cc, agg, cg


@njit(cache=True, nogil=True)
def _cell_keys(verts, h):
    """One integer per grid cell floor(verts / h), ordered as the (z, y, x) cell indices."""
    V = verts.shape[0]
    k3 = np.empty((V, 3), np.int64)
    lo = np.zeros(3, np.int64)
    hi = np.zeros(3, np.int64)
    for i in range(V):
        for a in range(3):
            k = np.int64(np.floor(verts[i, a] / h))
            k3[i, a] = k
            if i == 0 or k < lo[a]:
                lo[a] = k
            if i == 0 or k > hi[a]:
                hi[a] = k
    key = np.empty(V, np.int64)
    s1, s2 = hi[1] - lo[1] + 1, hi[2] - lo[2] + 1
    for i in range(V):
        key[i] = ((k3[i, 0] - lo[0]) * s1 + (k3[i, 1] - lo[1])) * s2 + (k3[i, 2] - lo[2])
    return key


@njit(cache=True, nogil=True)
def _cell_sums(cell, C, verts, mesh_n, ct_n):
    """Per-cell count, centroid, normal sums and second moments (Q: rel rel, R: rel mesh_n,
    rel = vertex - centroid), each summed vertex by vertex in index order, as np.bincount
    sums (bitwise the same), in two passes instead of twenty-two."""
    cnt = np.zeros(C)
    sv, sn, sg = np.zeros((C, 3)), np.zeros((C, 3)), np.zeros((C, 3))
    for i in range(cell.shape[0]):
        k = cell[i]
        cnt[k] += 1.0
        for a in range(3):
            sv[k, a] += verts[i, a]
            sn[k, a] += mesh_n[i, a]
            sg[k, a] += ct_n[i, a]
    cc = np.empty((C, 3))
    for k in range(C):
        for a in range(3):
            cc[k, a] = sv[k, a] / cnt[k]
    Q, R = np.zeros((6, C)), np.zeros((9, C))
    for i in range(cell.shape[0]):
        k = cell[i]
        r0, r1, r2 = verts[i, 0] - cc[k, 0], verts[i, 1] - cc[k, 1], verts[i, 2] - cc[k, 2]
        Q[0, k] += r0 * r0
        Q[1, k] += r0 * r1
        Q[2, k] += r0 * r2
        Q[3, k] += r1 * r1
        Q[4, k] += r1 * r2
        Q[5, k] += r2 * r2
        for b in range(3):
            R[b, k] += r0 * mesh_n[i, b]
            R[3 + b, k] += r1 * mesh_n[i, b]
            R[6 + b, k] += r2 * mesh_n[i, b]
    return cnt, cc, sn, sg, Q, R


@njit(cache=True, nogil=True)
def _cell_graph(cell, C, indptr, indices):
    """CSR of the cells joined by a mesh edge; rows sorted ascending, no duplicates.

    The vertices are read in index order (a mesh's neighbours have nearby indices, so the
    reads stay in cache; in cell order they did not): each cell's row is kept sorted as it
    fills, in a slot sized by its edges that leave the cell (a few cells each)."""
    ptr = np.zeros(C + 1, np.int64)
    for v in range(cell.shape[0]):
        c = cell[v]
        for e in range(indptr[v], indptr[v + 1]):
            if cell[indices[e]] != c:
                ptr[c + 1] += 1
    for c in range(C):
        ptr[c + 1] += ptr[c]
    end = ptr[:-1].copy()
    buf = np.empty(ptr[C], np.int64)
    for v in range(cell.shape[0]):
        c = cell[v]
        for e in range(indptr[v], indptr[v + 1]):
            d = cell[indices[e]]
            if d == c:
                continue
            # (written out here and in _cell_graph_of_faces: as a shared function, even
            # inlined, the insertion ran 1.6-1.8x slower)
            j = end[c]  # insertion point in the sorted row, unless d is in it already
            while j > ptr[c] and buf[j - 1] > d:
                j -= 1
            if j > ptr[c] and buf[j - 1] == d:
                continue
            for m in range(end[c], j, -1):
                buf[m] = buf[m - 1]
            buf[j] = d
            end[c] += 1
    return _compact_rows(buf, ptr, end, C)


@njit(cache=True, nogil=True)
def _compact_rows(buf, ptr, end, C):
    # the filled part of each row's slot, as one CSR
    out_ptr = np.zeros(C + 1, np.int64)
    for c in range(C):
        out_ptr[c + 1] = out_ptr[c] + end[c] - ptr[c]
    out = np.empty(out_ptr[C], np.int64)
    for c in range(C):
        out[out_ptr[c] : out_ptr[c + 1]] = buf[ptr[c] : end[c]]
    return out_ptr, out


@njit(cache=True, nogil=True)
def _cell_graph_of_faces(cell, C, faces):
    """:func:`_cell_graph` from the faces' sides instead of the vertex adjacency: the same
    CSR (rows sorted ascending, no duplicates), since the adjacency's edges are the sides."""
    ptr = np.zeros(C + 1, np.int64)
    for f in range(faces.shape[0]):
        for j in range(3):
            ca, cb = cell[faces[f, j]], cell[faces[f, (j + 1) % 3]]
            if ca != cb:
                ptr[ca + 1] += 1
                ptr[cb + 1] += 1
    for c in range(C):
        ptr[c + 1] += ptr[c]
    end = ptr[:-1].copy()
    buf = np.empty(ptr[C], np.int64)
    for f in range(faces.shape[0]):
        for j in range(3):
            ca, cb = cell[faces[f, j]], cell[faces[f, (j + 1) % 3]]
            if ca == cb:
                continue
            for c, d in ((ca, cb), (cb, ca)):
                k = end[c]  # insertion point in the sorted row, unless d is in it already
                while k > ptr[c] and buf[k - 1] > d:
                    k -= 1
                if k > ptr[c] and buf[k - 1] == d:
                    continue
                for m in range(end[c], k, -1):
                    buf[m] = buf[m - 1]
                buf[k] = d
                end[c] += 1
    return _compact_rows(buf, ptr, end, C)


# long only by its numpydoc docstring (under 70 lines of code)
def adaptive_curvature(
    verts,
    normals,
    indptr,
    indices,
    *,
    seeds=None,
    faces=None,
    r0=ADAPTIVE_DEFAULTS["r0"],
    c=ADAPTIVE_DEFAULTS["c"],
    r_min=ADAPTIVE_DEFAULTS["r_min"],
    r_max=ADAPTIVE_DEFAULTS["r_max"],
    r_fine=ADAPTIVE_DEFAULTS["r_fine"],
    cell_mm=ADAPTIVE_DEFAULTS["cell_mm"],
    sigma_frac=ADAPTIVE_DEFAULTS["sigma_frac"],
    blend=ADAPTIVE_DEFAULTS["blend"],
    thin=ADAPTIVE_DEFAULTS["thin"],
    crest=ADAPTIVE_DEFAULTS["crest"],
    crest_ball=ADAPTIVE_DEFAULTS["crest_ball"],
    block_size=BLOCK_SIZE,
    psf_sigma=None,
    psf_hess_mm=None,
    cells=None,
):
    """The ``adaptive`` estimator: normal-field fit, radius ``clip(c / |k|max, r_min, r_max)``.

    Parameters
    ----------
    verts, normals : (V, 3) array
        Vertices (mm, z/y/x) and unit normals into the lumen (the CT-gradient normals of
        ``tasks.surface``).
    indptr, indices : 1-D int arrays
        Vertex adjacency in CSR form (``tasks.neighbourhood.mesh_adjacency``).
    seeds : (S,) int array, optional
        Vertices to compute; default all.
    faces : (F, 3) int array, optional
        The mesh's faces: fits on patches larger than ``blend[1]`` times the local edge length
        use the mesh's own vertex normals (area-weighted face normals, flipped to agree with
        ``normals``); smaller patches, and every patch when ``faces`` is None, use ``normals``
        (blended linearly in between). docs/curvature.md says why.
    r0 : float
        First-pass radius (mm) that measures ``|k|max`` (CT normals, on r0 neighbourhoods;
        only seeds that stay on the vertex level, or whose r0 fit fails, get an r_fine search).
    c : float
        Arc (radians) the second-pass patch spans on the most curved direction.
    r_min, r_max : float
        Clip of the second-pass radius (mm).
    r_fine : float
        Patches up to this radius are fitted on the mesh vertices (pseudo-geodesic
        neighbourhoods); larger ones on the cells of a ``cell_mm`` grid (centroids, mean mesh
        normals, vertex counts as weights), 3-4x fewer samples where the surface is nearly flat
        and a vertex-level fit would be slow. A mesh chunk's halo must cover
        :func:`reach_mm` (``Estimator.radius_mm``; with ``psf_sigma``, r_fine more), or
        :func:`vertex_reach_mm` (``psf=True`` with ``psf_sigma``) when ``cells`` are given.
    cell_mm : float
        Cell size of the coarse level.
    sigma_frac : float
        Gaussian weight sigma as a fraction of the radius.
    blend : (float, float)
        Patch radii, in units of the longest mesh edge within 2 mm of the seed, between
        which the CT-gradient normals hand over to the mesh normals (the coarse cells always
        use the mesh normals).
    thin : (float, float) or None
        ``(k_thin, edge_mm)``: where the first pass reads ``|k|max >= k_thin`` (mm^-1) and the
        longest mesh edge within 2 mm of the seed is at most ``edge_mm``, the fit uses the mesh
        normals alone (a thin fold crest on a finely sampled mesh, docs/curvature.md). None:
        the blend alone decides.
    crest : (float, float) or None
        ``(k_crest, ratio)``: where the first pass reads a ridge (``|k|max >= k_crest`` mm^-1
        and ``|k|min <= ratio |k|max``: a fold crest, never a polyp's elliptic cap), the
        second-pass patch is an ellipse whose axis along the least curved direction spans
        ``c / |k|min`` (c radians of arc), up to r_fine. None: round patches.
    crest_ball : (float, float, float, float) or None
        ``(ratio, edge_mm, ball_mm, wide_mm)``: on a ridge (``crest``) whose second-pass
        radius is under ``ratio`` times the longest mesh edge within 2 mm of the seed, where
        that edge exceeds ``edge_mm`` (a coarsely sampled crest), the shape operator is the
        mesh's normal-cycle curvature measure in a ball of ``ball_mm`` (needs ``faces``; the
        PSF correction leaves those seeds as measured), unless the measure reads a crest wider
        than ``wide_mm`` (|H| < 1 / (2 wide_mm)), which the fit keeps. None (or
        ``crest=None``): the fit everywhere.
    block_size : int
        Seeds per block (bounds memory; the result does not depend on it).
    psf_sigma : float or None
        The scan's PSF sigma (mm, ``tasks.psf.psf_sigma``): undo the blur's shift of the
        iso-surface (``tasks.psf.blur_terms``, ``tasks.psf.apply_blur``; the estimator ``adaptive-psf``). None
        or 0: the uncorrected estimator, bitwise. The correction reads the estimator's own H
        up to ``r_fine`` beyond each seed (a chunk needs that much more halo).
    psf_hess_mm : float, optional
        Smallest disc radius of the correction's Hessian fit (default
        ``tasks.psf.PSF_DEFAULTS["hess_mm"]``).
    cells : CoarseCells, optional
        The coarse cells of the whole mesh these vertices belong to (:func:`coarse_cells` with
        the same faces, seen through :meth:`CoarseCells.of` from a chunk); default: made from
        ``verts`` (the same cells where the halo covers :func:`reach_mm`).

    Returns
    -------
    dict of (S,) arrays
        ``k1, k2, H, K`` (mm^-1, lumen convention), ``radius`` (second-pass radius),
        ``n_samples`` (vertices, or cells on the coarse level), ``seeds``.
    """
    if psf_sigma is not None and not (np.isfinite(psf_sigma) and 0.0 <= psf_sigma <= 3.0):
        raise ValueError(f"psf_sigma must be None or a PSF sigma in 0..3 mm, got {psf_sigma!r}")
    params = {
        "r0": r0,
        "c": c,
        "r_min": r_min,
        "r_max": r_max,
        "r_fine": r_fine,
        "cell_mm": cell_mm,
        "sigma_frac": sigma_frac,
        "blend": blend,
        "thin": thin,
        "crest": crest,
        "crest_ball": crest_ball,
        "block_size": block_size,
    }
    if psf_sigma:  # None or 0: the uncorrected estimator, bitwise
        terms = adaptive_blur_terms(
            verts,
            normals,
            indptr,
            indices,
            seeds=seeds,
            faces=faces,
            psf_hess_mm=psf_hess_mm,
            cells=cells,
            **params,
        )
        return corrected_curvature(terms, float(psf_sigma))
    verts, normals, mesh_n, graph, seeds = _prepared(verts, normals, indptr, indices, seeds, faces, params)
    cache = _given_cells(cells, len(verts), params["cell_mm"])
    Sop, radius, n_samples, _, _ = _shape_operators(
        verts, normals, mesh_n, graph, seeds, faces=faces, cache=cache, **params
    )
    k1, k2, H, K = _principal(Sop[:, 0], Sop[:, 1], Sop[:, 2])
    return {"k1": k1, "k2": k2, "H": H, "K": K, "radius": radius, "n_samples": n_samples, "seeds": seeds}


def adaptive_blur_terms(
    verts, normals, indptr, indices, *, seeds=None, faces=None, psf_hess_mm=None, cells=None, **params
):
    """``adaptive-psf`` before its PSF sigma is known (``tasks.psf.blur_terms``).

    Takes :func:`adaptive_curvature`'s arguments but ``psf_sigma``; returns a dict of (S,)
    arrays: the uncorrected shape operator ``sop_a, sop_b, sop_c``, the Hessian of H
    ``hess_a, hess_b, hess_c`` (NaN where not fitted), ``as_measured`` (1 where the
    correction leaves the seed as measured: the crest ball's), ``radius``, ``n_samples`` and
    ``seeds``, each row of one seed. :func:`corrected_curvature` of it with ``sigma`` is
    ``adaptive_curvature(..., psf_sigma=sigma)`` bit for bit, so the distributed workflow
    fits the chunks while the sigma task measures the blur.
    """
    from .psf import blur_terms

    params = {**ADAPTIVE_DEFAULTS, "block_size": BLOCK_SIZE, **params}
    verts, normals, mesh_n, graph, seeds = _prepared(verts, normals, indptr, indices, seeds, faces, params)
    cache = _given_cells(cells, len(verts), params["cell_mm"])  # (and the edge lengths, for both calls)

    by_ball = {}

    def shape_at(ids):
        # the r_fine neighbourhoods the fine pass searched are kept for the Hessian fit
        kept: list = []
        Sop, radius, n_samples, ball, fits = _shape_operators(
            verts, normals, mesh_n, graph, ids, faces=faces, keep=kept, cache=cache, **params
        )
        if "seeds" not in by_ball:  # (blur_terms asks for the seeds first, then for their discs' vertices)
            by_ball["seeds"] = ball
        # the Hessian of H is fitted on the fits' H: the crest ball changes no other vertex
        return Sop, radius, n_samples, kept, fits

    Sop, radius, n_samples, hess = blur_terms(
        verts, normals, graph, seeds, shape_at, fine_mm=params["r_fine"], hess_mm=psf_hess_mm
    )
    out = {f"sop_{k}": Sop[:, j] for j, k in enumerate("abc")}
    out.update({f"hess_{k}": hess[:, j] for j, k in enumerate("abc")})
    # the crest ball's seeds are left as measured: the measure integrates the crest's whole
    # turning, which the blur redistributes along the crest but does not change
    out["as_measured"] = by_ball["seeds"].astype(np.uint8)
    return {**out, "radius": radius, "n_samples": n_samples, "seeds": seeds}


def corrected_curvature(terms, sigma: float) -> dict:
    """:func:`adaptive_curvature`'s result from :func:`adaptive_blur_terms` (or the same
    columns merged from mesh chunks) and the scan's PSF sigma (mm; 0: the uncorrected
    estimator, bit for bit)."""
    from .psf import apply_blur

    if not (np.isfinite(sigma) and 0.0 <= sigma <= 3.0):
        raise ValueError(f"sigma must be a PSF sigma in 0..3 mm, got {sigma!r}")
    Sop = np.column_stack([np.asarray(terms[f"sop_{k}"], dtype=np.float64) for k in "abc"])
    if sigma:
        hess = np.column_stack([np.asarray(terms[f"hess_{k}"], dtype=np.float64) for k in "abc"])
        kept = terms.get("as_measured")
        Sop = apply_blur(Sop, hess, float(sigma), keep=None if kept is None else np.asarray(kept) > 0)
    k1, k2, H, K = _principal(Sop[:, 0], Sop[:, 1], Sop[:, 2])
    out = {"k1": k1, "k2": k2, "H": H, "K": K, "radius": terms["radius"], "n_samples": terms["n_samples"]}
    if "seeds" in terms:
        out["seeds"] = terms["seeds"]
    return out


def _given_cells(cells, n_vertices: int, cell_mm: float) -> dict:
    """The ``cache`` of :func:`_shape_operators` holding ``cells`` (checked), or empty."""
    if cells is None:
        return {}
    if not isinstance(cells, CoarseCells):
        raise TypeError(f"cells must be CoarseCells (adaptive.coarse_cells), got {type(cells).__name__}")
    if cells.n_vertices != n_vertices:
        raise ValueError(f"cells describe {cells.n_vertices} vertices, the mesh has {n_vertices}")
    if cells.cell_mm != float(cell_mm):
        raise ValueError(f"cells were made at cell_mm {cells.cell_mm}, the fit asks for {cell_mm}")
    return {"cells": cells}


def _prepared(verts, normals, indptr, indices, seeds, faces, params):
    """Checked inputs, the mesh normals of the wide fits, the seeds and the search graph."""
    from .neighbourhood import prepare_graph

    _check_parameters(**params)
    verts = _as_points(verts, "verts")
    normals = _as_points(normals, "normals")
    if normals.shape != verts.shape:
        raise ValueError(f"normals shape {normals.shape} does not match verts {verts.shape}")
    mesh_n = normals if faces is None else oriented_mesh_normals(verts, faces, normals)
    seeds = np.arange(len(verts)) if seeds is None else np.asarray(seeds, dtype=np.int64).ravel()
    graph = prepare_graph(verts, indptr, indices)  # once for all blocks
    return verts, normals, mesh_n, graph, seeds


def _shape_operators(
    verts,
    normals,
    mesh_n,
    graph,
    seeds,
    *,
    r0,
    c,
    r_min,
    r_max,
    r_fine,
    cell_mm,
    sigma_frac,
    blend,
    thin,
    block_size,
    crest=None,
    crest_ball=None,
    faces=None,
    keep=None,
    cache=None,
):
    """Shape operators (a, b, c) of ``seeds`` in the frames ``local_frames(normals[seeds])``,
    (S, 3), with the second-pass radius (S,), sample counts (S,), the rows the crest ball
    measured (S,) bool and the shape operators with the fits in those rows (S, 3; Sop itself
    when there are none): ``adaptive_curvature`` without the final eigenvalues. Each seed's
    result does not depend on the other seeds
    (to float rounding: the coarse fit sums a cell's seeds in one matrix product).
    ``keep`` (a list): the r_fine neighbourhoods of the vertex-level seeds are appended to it.
    ``cache`` (a dict): what depends on the mesh alone (edge lengths, coarse cells), kept for
    the next call on the same mesh (the PSF correction calls twice)."""
    S = len(seeds)
    Sop = np.full((S, 3), np.nan)
    radius = np.empty(S)
    n_samples = np.zeros(S, np.int64)
    by_ball = np.zeros(S, bool)
    replaced = []  # (rows, the fits) where the crest ball replaced them
    cache = {} if cache is None else cache
    ball = None
    if crest_ball is not None and crest is not None and faces is not None:
        faces = np.ascontiguousarray(faces, dtype=np.int64)

        def vertex_faces():  # (made on the first crest that needs it, once per mesh)
            if "vertex_faces" not in cache:
                cache["vertex_faces"] = _vertex_faces(faces, len(verts))
            return cache["vertex_faces"]

        ball = (*(float(x) for x in crest_ball), faces, vertex_faces)
    if "longest" not in cache:
        # longest edge at each vertex: the mesh's own sampling there (1.5 mm slices: ~1.6 mm)
        cache["longest"] = _longest_edges(graph, len(verts))
    longest = cache["longest"]
    fit = {"r0": r0, "c": c, "r_min": r_min, "r_max": r_max, "r_fine": r_fine, "sigma_frac": sigma_frac}
    for k in range(0, S, int(block_size)):
        sl = slice(k, min(S, k + int(block_size)))
        Sop[sl], radius[sl], n_samples[sl], by_ball[sl], fitted = _fine_block(
            verts,
            normals,
            mesh_n,
            graph,
            seeds[sl],
            longest,
            fit=fit,
            blend=blend,
            thin=thin,
            crest=crest,
            keep=keep,
            ball=ball,
        )
        if fitted is not None:
            replaced.append((k + fitted[0], fitted[1]))
    coarse = np.flatnonzero(radius > r_fine)
    if len(coarse):
        if "cells" not in cache:  # (none given: this mesh's own, made once for both PSF calls)
            parts = _coarse_cells(verts, graph.parts[1], graph.parts[2], mesh_n, normals, cell_mm)
            cache["cells"] = CoarseCells(cell_mm, parts)
        _coarse_fit(
            verts,
            normals,
            seeds,
            coarse,
            radius,
            r_max,
            cell_mm,
            sigma_frac,
            Sop,
            n_samples,
            cache["cells"].parts,
            cache["cells"].graph,
        )
    fit_sop = Sop.copy() if replaced else Sop
    for rows, fits in replaced:
        fit_sop[rows] = fits
    return Sop, radius, n_samples, by_ball, fit_sop


def _check_parameters(
    r0, c, r_min, r_max, r_fine, cell_mm, sigma_frac, blend, thin, block_size, crest=None, crest_ball=None
):
    if not (0 < r_min <= r0 <= r_fine <= r_max):
        raise ValueError(
            f"radii must satisfy 0 < r_min <= r0 <= r_fine <= r_max, got {r_min}, {r0}, {r_fine}, {r_max}"
        )
    if not (c > 0 and cell_mm > 0 and sigma_frac > 0):
        raise ValueError(f"c, cell_mm and sigma_frac must be > 0, got {c}, {cell_mm}, {sigma_frac}")
    if not (0 < blend[0] < blend[1]):
        raise ValueError(f"blend must be two increasing edge multiples, got {blend}")
    if thin is not None and not (len(thin) == 2 and thin[0] > 0 and thin[1] > 0):
        raise ValueError(f"thin must be None or (k_thin > 0, edge_mm > 0), got {thin}")
    if crest is not None and not (len(crest) == 2 and crest[0] > 0 and 0 <= crest[1] < 1):
        raise ValueError(f"crest must be None or (k_crest > 0, ratio in [0, 1)), got {crest}")
    if crest_ball is not None and not (
        len(crest_ball) == 4
        and crest_ball[0] > 0
        and crest_ball[1] >= 0
        and 0 < crest_ball[2] <= 0.5 * r_fine
        and crest_ball[3] > 0
    ):
        # (the ball's faces and edges must lie within the r_fine neighbourhood its candidates
        # come from: a corner can be an edge length beyond the ball)
        raise ValueError(
            "crest_ball must be None or (ratio > 0, edge_mm >= 0, ball_mm in (0, r_fine / 2], wide_mm > 0), "
            f"got {crest_ball}"
        )
    if int(block_size) < 1:
        raise ValueError(f"block_size must be >= 1, got {block_size}")


def _blended(out, r, edge_len, kmax, blend, thin):
    # small patches (strong curvature) trust the CT-gradient normals, large ones (weak
    # curvature) the mesh normals; "small" relative to the mesh's edges: docs/curvature.md
    lo, hi = blend
    t = np.clip((r / np.maximum(edge_len, 1e-9) - lo) / (hi - lo), 0.0, 1.0)
    if thin is not None:
        # a crest sharper than 1/k_thin (a fold thinner than about 3 mm): the derivative
        # filter behind the CT normals sees both sides and reads it flat; where the mesh
        # samples it finely (0.7 mm voxels) its own normals are the better ones
        t = np.where((kmax >= thin[0]) & (edge_len <= thin[1]), 1.0, t)
    t = t[:, None]
    return (1.0 - t) * out[:, 0:3] + t * out[:, 3:6]


def _crest_patch(out, kmax, c, r, r_fine, crest):
    """Along-crest direction (B, 2) in the (e1, e2) frames and stretch (B,) of the second-pass
    patch: where the first pass reads a ridge (|k|max >= crest[0], |k|min <= crest[1] |k|max),
    the patch spans c radians of arc along its least curved direction too, up to r_fine (the
    neighbourhood searched). A fold crest's curvature is nearly constant along it, so the
    longer axis averages the noise without adding bias. Also returns the ridge mask."""
    B = len(r)
    along, stretch = np.zeros((B, 2)), np.ones(B)
    if crest is None or B == 0:
        return along, stretch, np.zeros(B, bool)
    a, b, cc = out[:, 0], out[:, 1], out[:, 2]
    k1, k2, _, _ = _principal(a, b, cc)
    lo = np.minimum(np.abs(k1), np.abs(k2))
    ridge = np.isfinite(kmax) & (kmax >= crest[0]) & (lo <= crest[1] * kmax)
    # direction of the eigenvalue of smaller magnitude: theta is that of k1 (the larger)
    theta = 0.5 * np.arctan2(2.0 * b, a - cc) + np.where(np.abs(k1) >= np.abs(k2), 0.5 * np.pi, 0.0)
    along[:, 0], along[:, 1] = np.cos(theta), np.sin(theta)
    with np.errstate(divide="ignore"):
        length = np.minimum(c / lo, r_fine)
    stretch = np.where(ridge & (length > r), length / r, 1.0)
    along[stretch <= 1.0] = 0.0
    return along, stretch, ridge


@njit(cache=True, nogil=True)
def _disc_max(indptr, indices, distance, values, disc, rows):
    """max(values) over the neighbours closer than ``disc`` of the seeds ``rows`` (0 if none)."""
    out = np.zeros(rows.shape[0])
    for i in range(rows.shape[0]):
        m = 0.0
        for k in range(indptr[rows[i]], indptr[rows[i] + 1]):
            if distance[k] < disc and values[indices[k]] > m:
                m = values[indices[k]]
        out[i] = m
    return out


@njit(cache=True, nogil=True)
def _vertex_faces(faces, n_vertices):
    """Vertex-to-face incidence in CSR form (a counting sort: each vertex's faces in face order)."""
    ptr = np.zeros(n_vertices + 1, np.int64)
    for f in range(faces.shape[0]):
        for j in range(3):
            ptr[faces[f, j] + 1] += 1
    for v in range(n_vertices):
        ptr[v + 1] += ptr[v]
    fill = ptr[:-1].copy()
    idx = np.empty(ptr[-1], np.int64)
    for f in range(faces.shape[0]):
        for j in range(3):
            v = faces[f, j]
            idx[fill[v]] = f
            fill[v] += 1
    return ptr, idx


@njit(cache=True, nogil=True)
def _face_normal(verts, normals, faces, f, vote):
    """Unit normal of face f (by its winding), its area, and its side: +1 toward the lumen.

    The side is that of its corners' CT normals where they are decisive (within 60 degrees of
    the face's normal, summed); elsewhere (where the CT normals lie nearly in the surface: a
    fold thinner than the slices) the sign of ``vote``, the winding's agreement with the CT
    normals summed over the seed's neighbourhood. A consistently wound mesh then gets one side
    per ball whatever its CT normals do, and an inconsistently wound one still has each
    decisive face turned its own way."""
    a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
    ux, uy, uz = verts[b, 0] - verts[a, 0], verts[b, 1] - verts[a, 1], verts[b, 2] - verts[a, 2]
    wx, wy, wz = verts[c, 0] - verts[a, 0], verts[c, 1] - verts[a, 1], verts[c, 2] - verts[a, 2]
    nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
    length = np.sqrt(nx * nx + ny * ny + nz * nz)
    if length == 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    nx, ny, nz = nx / length, ny / length, nz / length
    sx, sy, sz = 0.0, 0.0, 0.0
    for k in range(3):
        v = faces[f, k]
        sx += normals[v, 0]
        sy += normals[v, 1]
        sz += normals[v, 2]
    side = nx * sx + ny * sy + nz * sz
    if abs(side) >= 0.5 * np.sqrt(sx * sx + sy * sy + sz * sz):
        s = 1.0 if side >= 0.0 else -1.0
    else:
        s = 1.0 if vote >= 0.0 else -1.0
    return nx, ny, nz, 0.5 * length, s


@njit(cache=True, nogil=True)
def _crest_ball_kernel(
    verts, normals, faces, vf_ptr, vf_idx, gptr, gidx, nptr, nidx, rows, centre, e1, e2, ball, longest, out
):
    """Normal-cycle curvature measure (Cohen-Steiner & Morvan) in a ball of radius ``ball``
    around vertex ``centre[i]``: over the edges, the signed dihedral angle times the length of
    the edge inside the ball, over the area of the faces whose centroid lies inside; out[i] =
    the shape operator (a, b, c) in the frame (e1[i], e2[i]), NaN where the ball holds no face.

    The candidates are the vertices of neighbourhood row ``rows[i]`` (pseudo-geodesic: the far
    wall across a narrow lumen only where it is within r_fine along the surface); each face and
    edge counts once, whatever the numbering. An edge with other than two faces does not turn
    (a duplicated face's area counts twice: meshes from marching cubes have neither).
    H is the measure's trace over the area; the anisotropy (the principal directions and the
    difference of the principal values) is its tensor's tangent part, which keeps the edge
    directions: an edge turning the surface by beta bends it across itself.
    """
    V = verts.shape[0]
    mark = np.full(V, -1, np.int64)
    r2 = ball * ball
    for i in range(rows.shape[0]):
        r = rows[i]
        p = centre[i]
        px, py, pz = verts[p, 0], verts[p, 1], verts[p, 2]
        # only the vertices within ball + their own longest edge: a face's centroid is within
        # two thirds of a median, at most its longest side at that corner, of each corner, and
        # an edge that enters the ball has both ends within its length of it
        for k in range(nptr[r], nptr[r + 1]):
            j = nidx[k]
            dx, dy, dz = verts[j, 0] - px, verts[j, 1] - py, verts[j, 2] - pz
            reach = ball + longest[j]
            if dx * dx + dy * dy + dz * dz <= reach * reach:
                mark[j] = i
        area = 0.0
        vote = 0.0
        turn = 0.0
        t11 = 0.0
        t12 = 0.0
        t22 = 0.0
        for k in range(nptr[r], nptr[r + 1]):
            j = nidx[k]
            if mark[j] != i:
                continue
            # the faces whose first marked corner (in vertex order) is j: the area in the ball,
            # and the winding's agreement with the CT normals around it
            for q in range(vf_ptr[j], vf_ptr[j + 1]):
                f = vf_idx[q]
                first = True
                for m in range(3):
                    w = faces[f, m]
                    if w < j and mark[w] == i:
                        first = False
                if not first:
                    continue
                fx, fy, fz, fa_area, _ = _face_normal(verts, normals, faces, f, 0.0)
                for m in range(3):
                    w = faces[f, m]
                    vote += fa_area * (fx * normals[w, 0] + fy * normals[w, 1] + fz * normals[w, 2])
                cx = (verts[faces[f, 0], 0] + verts[faces[f, 1], 0] + verts[faces[f, 2], 0]) / 3.0 - px
                cy = (verts[faces[f, 0], 1] + verts[faces[f, 1], 1] + verts[faces[f, 2], 1]) / 3.0 - py
                cz = (verts[faces[f, 0], 2] + verts[faces[f, 1], 2] + verts[faces[f, 2], 2]) / 3.0 - pz
                if cx * cx + cy * cy + cz * cz <= r2:
                    area += fa_area
        for k in range(nptr[r], nptr[r + 1]):
            j = nidx[k]
            if mark[j] != i:
                continue
            # the edges (j, l), each once: from the smaller end when both are marked
            for q in range(gptr[j], gptr[j + 1]):
                l = gidx[q]
                if l < j and mark[l] == i:
                    continue
                ox, oy, oz = verts[j, 0] - px, verts[j, 1] - py, verts[j, 2] - pz
                lx, ly, lz = verts[l, 0] - verts[j, 0], verts[l, 1] - verts[j, 1], verts[l, 2] - verts[j, 2]
                ll = lx * lx + ly * ly + lz * lz
                lo = lx * ox + ly * oy + lz * oz
                disc = lo * lo - ll * (ox * ox + oy * oy + oz * oz - r2)
                if disc <= 0.0 or ll == 0.0:
                    continue
                root = np.sqrt(disc)
                d1 = min(max((-lo - root) / ll, 0.0), 1.0)
                d2 = min(max((-lo + root) / ll, 0.0), 1.0)
                inside = (d2 - d1) * np.sqrt(ll)
                if inside <= 0.0:
                    continue
                # the edge's two faces (a boundary or non-manifold edge does not turn)
                fa = -1
                fb = -1
                n_shared = 0
                for q2 in range(vf_ptr[j], vf_ptr[j + 1]):
                    f = vf_idx[q2]
                    if faces[f, 0] == l or faces[f, 1] == l or faces[f, 2] == l:
                        n_shared += 1
                        if fa < 0:
                            fa = f
                        else:
                            fb = f
                if n_shared != 2:
                    continue
                ax, ay, az, _, sa = _face_normal(verts, normals, faces, fa, vote)
                bx, by, bz, _, sb = _face_normal(verts, normals, faces, fb, vote)
                ax, ay, az, bx, by, bz = sa * ax, sa * ay, sa * az, sb * bx, sb * by, sb * bz
                # atan2, not arccos: a nearly flat edge's angle keeps its digits (numbering changes
                # the last bit of the normals, which arccos near 1 would make 1e-8 of the angle)
                sx, sy, sz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
                beta = np.arctan2(np.sqrt(sx * sx + sy * sy + sz * sz), ax * bx + ay * by + az * bz)
                opp = faces[fb, 0] + faces[fb, 1] + faces[fb, 2] - j - l
                # fb's far corner below fa's plane: the surface bends away from the lumen there
                below = (
                    (verts[opp, 0] - verts[j, 0]) * ax
                    + (verts[opp, 1] - verts[j, 1]) * ay
                    + (verts[opp, 2] - verts[j, 2]) * az
                ) < 0.0
                wgt = (-beta if below else beta) * inside
                turn += wgt
                inv = 1.0 / np.sqrt(ll)
                u1 = (lx * e1[i, 0] + ly * e1[i, 1] + lz * e1[i, 2]) * inv
                u2 = (lx * e2[i, 0] + ly * e2[i, 1] + lz * e2[i, 2]) * inv
                t11 += wgt * u1 * u1
                t12 += wgt * u1 * u2
                t22 += wgt * u2 * u2
        if area > 0.0:
            H = 0.5 * turn / area
            # the shape operator bends across each edge: the tensor turned by 90 degrees
            shift = H - 0.5 * (t11 + t22) / area
            out[i, 0] = t22 / area + shift
            out[i, 1] = -t12 / area
            out[i, 2] = t11 / area + shift
        else:
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            out[i, 2] = np.nan
    return out


def _crest_ball(verts, normals, faces, vf, graph, nb, rows, ball, longest=None):
    """:func:`_crest_ball_kernel` for neighbourhood rows ``rows`` of ``nb`` (their seeds'
    frames ``local_frames(normals[seed])``): (len(rows), 3) shape operators. ``longest``: each
    vertex's longest edge (from the graph when None)."""
    if longest is None:
        longest = _longest_edges(graph, len(verts))
    centre = np.asarray(nb.seeds, dtype=np.int64)[rows]
    nn = normals[centre]
    e1, e2 = local_frames(nn / np.linalg.norm(nn, axis=1, keepdims=True))
    out = np.empty((len(rows), 3))
    _crest_ball_kernel(
        verts,
        normals,
        faces,
        vf[0],
        vf[1],
        graph.parts[1],
        graph.parts[2],
        np.asarray(nb.indptr, dtype=np.int64),
        np.asarray(nb.indices, dtype=np.int64),
        np.asarray(rows, dtype=np.int64),
        centre,
        np.ascontiguousarray(e1),
        np.ascontiguousarray(e2),
        float(ball),
        longest,
        out,
    )
    return out


def _longest_edges(graph, n_vertices: int) -> np.ndarray:
    """The longest edge at each vertex of a prepared graph (0 where none)."""
    gptr, elen = graph.parts[1], graph.parts[3]
    out = np.zeros(n_vertices)
    has = np.diff(gptr) > 0
    if elen.size:
        out[has] = np.maximum.reduceat(elen, gptr[:-1][has])
    return out


def warm_crest_ball(verts, normals, faces, indptr, indices) -> None:
    """Run the crest ball's compiled steps once on a few vertices (``tasks.pipeline.warm_up``:
    its small surface has no crest the ball would measure)."""
    from .neighbourhood import prepare_graph, pseudo_geodesic_neighbourhood

    faces = np.ascontiguousarray(faces, dtype=np.int64)
    graph = prepare_graph(verts, indptr, indices)
    nb = pseudo_geodesic_neighbourhood(
        verts, None, None, 2.0, seeds=np.arange(min(4, len(verts))), graph=graph
    )
    _crest_ball(
        verts, normals, faces, _vertex_faces(faces, len(verts)), graph, nb, np.arange(len(nb.seeds)), 1.5
    )


def _fine_block(
    verts, normals, mesh_n, graph, seeds, longest, *, fit, blend, thin, crest=None, keep=None, ball=None
):
    """One block of seeds: the first pass (radius from |k|max) and the vertex-level second
    pass; (S_op (B, 3) with NaN rows left for the coarse level, radius (B,), n_samples (B,),
    by_ball (B,): the rows the crest ball measured, fitted: None or (rows, (n, 3)) the fits it
    replaced there). ``ball``: ``(ratio, edge_mm, ball_mm, wide_mm, faces, vertex_faces)`` of
    the crest ball (:func:`_shape_operators`), or None."""
    from .neighbourhood import pseudo_geodesic_neighbourhood

    r0, r_fine, sf = fit["r0"], fit["r_fine"], fit["sigma_frac"]
    B = len(seeds)
    Sop = np.full((B, 3), np.nan)
    n_samples = np.zeros(B, np.int64)
    by_ball = np.zeros(B, bool)
    fitted = None  # the fits the crest ball replaced: (rows, their shape operators)
    # first pass on r0 neighbourhoods: a 3 mm search costs a quarter of a 5 mm one, and
    # most seeds (the weakly curved wall) never need more from the vertex level
    nb = pseudo_geodesic_neighbourhood(verts, None, None, r0, seeds=seeds, graph=graph)
    out, _ = _fit(verts, normals, None, nb, np.full(len(nb), float(r0)), r0, sf)
    # the radius comes from the CT normals alone: they do not depend on the triangulation,
    # so the radius (and the fine/coarse choice) is the same for any meshing of the volume
    kmax = _kmax(out)
    retry = ~np.isfinite(kmax)  # too few samples within r0: retried on r_fine below
    r = _radius(kmax, fit["c"], fit["r_min"], fit["r_max"])
    along, stretch, ridge = _crest_patch(out, kmax, fit["c"], r, r_fine, crest)
    sub = np.flatnonzero((r <= r_fine) | retry)
    if len(sub):
        # the mesh's own sampling near the seed (about 1.6 mm on 1.5 mm slices, 1 mm on 0.7 mm
        # voxels): a maximum over a 2 mm disc barely depends on the triangulation; only the
        # seeds that may be fitted on the vertices read it (the blend)
        edge = _disc_max(nb.indptr, nb.indices, nb.distance, longest, EDGE_DISC_MM, sub)
        nb = pseudo_geodesic_neighbourhood(verts, None, None, r_fine, seeds=seeds[sub], graph=graph)
        again = retry[sub]
        if again.any():
            # the first pass again, its radius free to grow up to r_fine
            out, _ = _fit(verts, normals, None, nb, np.where(again, r0, np.nan), r_fine, sf)
            r[sub[again]] = _radius(_kmax(out)[again], fit["c"], fit["r_min"], fit["r_max"])
        take = r[sub] <= r_fine
        out, _ = _fit(
            verts, normals, mesh_n, nb, np.where(take, r[sub], np.nan), r_fine, sf, along[sub], stretch[sub]
        )
        rows = sub[take]
        Sop[rows] = _blended(out[take], r[rows], edge[take], kmax[rows], blend, thin)
        n_samples[rows] = out[take, 6].astype(np.int64)
        if ball is not None:
            # a crest patch narrower than the mesh's sampling across it: the ball measure
            ratio, edge_mm, ball_mm, wide_mm, faces, vertex_faces = ball
            narrow = np.flatnonzero(take & ridge[sub] & (r[sub] < ratio * edge) & (edge > edge_mm))
            if len(narrow):
                S_ball = _crest_ball(
                    verts, normals, faces, vertex_faces(), graph, nb, narrow, ball_mm, longest
                )
                # a crest the ball itself reads wider than wide_mm (|H| < 1 / (2 wide_mm)) stays
                # with the fit: the ball's fixed size suits crests of 1-2 mm, and the fits read
                # wider ones well
                H_ball = 0.5 * (S_ball[:, 0] + S_ball[:, 2])
                ok = np.isfinite(S_ball).all(axis=1) & (np.abs(H_ball) >= 0.5 / wide_mm)
                fitted = (sub[narrow[ok]], Sop[sub[narrow[ok]]].copy())
                Sop[sub[narrow[ok]]] = S_ball[ok]
                by_ball[sub[narrow[ok]]] = True
        if keep is not None:  # for the PSF correction's Hessian fit (tasks.psf)
            keep.append((nb, np.flatnonzero(take)))
    return Sop, r, n_samples, by_ball, fitted


def _coarse_fit(verts, normals, seeds, rows, radius, r_max, h, sigma_frac, Sop, n_samples, cells, graph=None):
    """Fits of ``seeds[rows]`` on the coarse cells (``cells``: :func:`_coarse_cells` of the
    mesh; see ``adaptive_curvature``; ``graph``: their graph prepared, or None), into Sop."""
    from .neighbourhood import pseudo_geodesic_neighbourhood

    cell, cp, agg, cg, cptr, cidx = cells
    # seeds grouped by cell: the seeds of one cell share its row of cells and the cells' sums
    # about its centroid (one matrix product for the group, _cell_fit_kernel)
    rows = rows[np.argsort(cell[seeds[rows]], kind="stable")]
    sv = seeds[rows]
    own, inv = np.unique(cell[sv], return_inverse=True)
    # one search per cell (from its centroid), wide enough for every seed in the cell
    nb = pseudo_geodesic_neighbourhood(cp, cptr, cidx, r_max + np.sqrt(3.0) * h, seeds=own, graph=graph)
    nn = normals[sv]
    e1, e2 = local_frames(nn)
    out = np.empty((len(sv), 4))
    _cell_fit_kernel(
        verts[sv],
        nn,
        np.ascontiguousarray(e1),
        np.ascontiguousarray(e2),
        inv.ravel().astype(np.int64),
        np.asarray(own, dtype=np.int64),
        nb.indptr,
        nb.indices,
        cp,
        agg,
        cg,
        radius[rows],
        float(sigma_frac),
        out,
    )
    Sop[rows] = out[:, 0:3]
    n_samples[rows] = out[:, 3].astype(np.int64)
