"""Accuracy of every curvature estimator on CT-like analytic phantoms (issue 3, item 8).

Each phantom is an analytic tissue (40 HU) / air (-1000 HU) object blurred by a Gaussian PSF
(sigma 0.7 mm) and sampled on a CT grid, with or without 20 HU white noise:

- ``sphere2.5``, ``sphere5``: tissue balls in air (polyps); blur computed exactly (the
  Gaussian-blurred ball indicator has a closed form);
- ``tube``: an air cylinder of radius 15 mm in tissue (the colon wall seen from the lumen),
  axis along y, closed by flat caps; erfc of the signed distance (R >> sigma);
- ``torus``: an air torus (tube radius 15 mm, ring radius 40 mm, ring in the y-x plane);
  erfc of the signed distance;
- ``fold`` (``fold2``): a 2.5 mm (2 mm) thick tissue slab with a semicircular crest
  (rho = 1.25 mm; 1 mm) standing 8 mm out of a flat wall into air, extruded along x, thickness
  along z (so the 1.5 mm slices cut across it); supersampled indicator blurred by
  ``gaussian_filter``. (A 1.5 mm fold was tried: at PSF 0.7 mm its -480 HU isosurface crest
  recedes so far that too few vertices lie within 1 mm of the true crest to score it.)
- ``ellipsoid``: a tissue ellipsoid with semi-axes 6, 4, 3 mm, rotated off the grid axes;
  supersampled.
- ``cap4.5``, ``cap6``: polyp caps, a tissue ball of radius R whose centre is R/2 above a flat
  wall; the cap within 90 degrees of its apex is scored. Blur exact (ball and half-space).

Air phantoms in tissue need nothing else; tissue objects in air sit inside a 3 mm tissue
frame on the y and x borders so that the project's lumen rule (air enclosed by body in every
axial slice) sees their air as lumen. The mesh, the normals and every curvature come from the
project's own pipeline: ``tasks.pipeline.prepare_surface`` then ``tasks.pipeline.estimate``.

Truth is the analytic curvature at the closest point of the *true* (unblurred) surface to each
vertex, in the lumen convention. Vertices further than 1 mm from the target surface (the frame,
the fold's wall) and vertices within 8 mm of a phantom end (tube caps, fold ends at the frame)
are excluded; for the fold only the crest (closest point on the arc within 60 degrees of the
apex) is scored.

    python benchmarks/phantom_accuracy.py [--out docs/figures] [--quick]
        [--phantoms sphere5,tube] [--methods two-stage,two-stage@3/2] [--tag radii]

Writes ``accuracy_phantoms.csv`` and ``accuracy_phantoms.png`` to ``--out`` and prints the
markdown tables of docs/curvature.md.
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage, special

from ctc_cad.tasks.candidates import sphericity_index
from ctc_cad.tasks.pipeline import estimate, prepare_surface

AIR_HU = -1000.0
TISSUE_HU = 40.0
PSF_MM = 0.7
NOISE_HU = 20.0
FRAME_MM = 3.0
END_MARGIN_MM = 8.0  # > r1 = 5 mm plus the kernel support, so no estimator sees an end
NEAR_MM = 1.0  # a vertex belongs to the target surface if it is this close to it
CREST_DEG = 60.0

GRIDS = {"aniso": (1.5, 0.7, 0.7), "iso": (0.7, 0.7, 0.7)}
METHODS = (
    "kernel",
    "paraboloid",
    "quadratic",
    "quadratic@3",
    "spline",
    "spline@3",
    "two-stage",
    "two-stage-spline",
    "adaptive",
)
PHANTOMS = (
    "sphere2.5",
    "sphere5",
    "sphere10",
    "cap4.5",
    "cap6",
    "tube",
    "torus",
    "fold",
    "fold2",
    "ellipsoid",
)
# Centre of every phantom off the voxel grid (mm), so no symmetry of the grid helps.
OFFSET = np.array([0.31, 0.17, -0.12])

FOLD_RHO = 1.25
FOLD_HEIGHT = 8.0
ELLIPSOID_AXES = (6.0, 4.0, 3.0)
TUBE_R, TUBE_LEN = 15.0, 50.0
TORUS_R, TORUS_r = 40.0, 15.0


@dataclass
class Phantom:
    """A CT-like volume and the analytic truth at points near its target surface."""

    name: str
    hu: np.ndarray  # (Z, Y, X) float32, HU
    spacing: tuple
    origin: np.ndarray
    truth: Callable  # truth(verts (V,3) mm) -> dict k1, k2, H, K, dist, use
    iso_H: float = np.nan  # H of the blurred volume's level set (spheres only), mm^-1


# ---- grids and blur ----------------------------------------------------------------------------


def _grid(lo, hi, spacing):
    """Origin and shape of a grid covering [lo, hi] (mm, z/y/x)."""
    sp = np.asarray(spacing, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    shape = tuple(int(np.ceil((h - l) / s)) + 1 for l, h, s in zip(lo, hi, sp, strict=True))
    return lo, shape


def _coords(origin, shape, spacing):
    return [o + np.arange(n) * s for o, n, s in zip(origin, shape, spacing, strict=True)]


def _phi(sd, sigma=PSF_MM):
    """Blurred indicator of a half-space at signed distance ``sd`` (positive inside)."""
    return 0.5 * special.erfc(-sd / (np.sqrt(2.0) * sigma))


def _blurred_ball(r, R, sigma=PSF_MM):
    """Exact Gaussian blur of the indicator of a ball of radius R, at distance r from its centre."""
    r = np.maximum(r, 1e-6)
    s2 = np.sqrt(2.0) * sigma
    a = 0.5 * (special.erf((R - r) / s2) + special.erf((R + r) / s2))
    b = (
        sigma
        / (r * np.sqrt(2 * np.pi))
        * (np.exp(-((R - r) ** 2) / (2 * sigma**2)) - np.exp(-((R + r) ** 2) / (2 * sigma**2)))
    )
    return a - b


def _supersampled(sd_fn, origin, shape, spacing, sigma=PSF_MM):
    """Blurred indicator by supersampling: anti-aliased indicator on a fine grid, Gaussian
    filter, then the fine samples at the voxel centres. ``sd_fn(Z, Y, X)`` -> signed distance
    (positive inside, only accurate near the surface)."""
    sp = np.asarray(spacing, float)
    fac = np.array([7 if s > 1.0 else 3 for s in sp])  # fine spacing 0.21-0.23 mm
    fine = sp / fac
    f_org = np.asarray(origin) - (fac - 1) // 2 * fine
    f_shape = tuple(int(n * f) for n, f in zip(shape, fac, strict=True))
    zf, yf, xf = _coords(f_org, f_shape, fine)
    out = np.empty(shape, np.float64)
    # slabs along z keep the fine grid's memory bounded
    zs = int(fac[0])
    step = max(1, 24 // zs)
    pad = int(np.ceil(4 * sigma / fine[0]))
    for k0 in range(0, shape[0], step):
        k1 = min(shape[0], k0 + step)
        j0, j1 = max(0, k0 * zs - pad), min(f_shape[0], k1 * zs + pad)
        Z, Y, X = np.meshgrid(zf[j0:j1], yf, xf, indexing="ij")
        ind = np.clip(0.5 + sd_fn(Z, Y, X) / fine.min(), 0.0, 1.0)
        blur = ndimage.gaussian_filter(ind, sigma / fine, mode="nearest")
        cz = np.arange(k0, k1) * zs + (zs - 1) // 2 - j0
        out[k0:k1] = blur[cz][:, (fac[1] - 1) // 2 :: fac[1], (fac[2] - 1) // 2 :: fac[2]][
            :, : shape[1], : shape[2]
        ]
    return out


def _frame_sd(Y, X, lo, hi):
    """Signed distance (positive in tissue) of the 3 mm tissue frame on the y and x borders."""
    return np.maximum.reduce(
        [lo[1] + FRAME_MM - Y, Y - (hi[1] - FRAME_MM), lo[2] + FRAME_MM - X, X - (hi[2] - FRAME_MM)]
    )


def _to_hu(tissue, noise, seed):
    hu = AIR_HU + (TISSUE_HU - AIR_HU) * tissue
    if noise:
        hu = hu + np.random.default_rng(seed).normal(0.0, noise, hu.shape)
    return hu.astype(np.float32)


def _union(*fractions):
    out = np.ones_like(fractions[0])
    for f in fractions:
        out *= 1.0 - f
    return 1.0 - out


def _sorted_k(ka, kb):
    return np.maximum(ka, kb), np.minimum(ka, kb)


def _truth_dict(k1, k2, dist, use):
    k1, k2 = np.asarray(k1, float), np.asarray(k2, float)
    return {"k1": k1, "k2": k2, "H": 0.5 * (k1 + k2), "K": k1 * k2, "dist": dist, "use": use}


# ---- phantoms ----------------------------------------------------------------------------------


def sphere(R, spacing, *, noise=NOISE_HU, seed=0):
    """Tissue ball of radius R (mm) in air, inside a tissue frame."""
    half = R + 8.0 + FRAME_MM
    lo, hi = np.array([-(R + 4.0), -half, -half]), np.array([R + 4.0, half, half])
    origin, shape = _grid(lo, hi, spacing)
    z, y, x = _coords(origin, shape, spacing)
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    c = OFFSET
    r = np.sqrt((Z - c[0]) ** 2 + (Y - c[1]) ** 2 + (X - c[2]) ** 2)
    tissue = _union(_blurred_ball(r, R), _phi(_frame_sd(Y, X, lo, hi)))

    def truth(v):
        d = np.linalg.norm(v - c, axis=1)
        k = np.full(len(v), -1.0 / R)
        return _truth_dict(k, k, np.abs(d - R), np.abs(d - R) < NEAR_MM)

    from scipy.optimize import brentq

    r_iso = brentq(lambda rr: _blurred_ball(rr, R) - 0.5, 0.3 * R, 1.5 * R)
    return Phantom(
        f"sphere{R:g}", _to_hu(tissue, noise, seed), tuple(spacing), origin, truth, iso_H=-1.0 / r_iso
    )


def tube(spacing, *, noise=NOISE_HU, seed=0, R=TUBE_R, length=TUBE_LEN):
    """Air cylinder of radius R along y, flat caps, in tissue: H = +1/(2R) from the lumen."""
    m = 6.0
    lo = np.array([-(R + m), -(length / 2 + m), -(R + m)])
    origin, shape = _grid(lo, -lo, spacing)
    z, y, x = _coords(origin, shape, spacing)
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    c = OFFSET
    d = np.sqrt((Z - c[0]) ** 2 + (X - c[2]) ** 2)
    sd_air = np.minimum(R - d, length / 2 - np.abs(Y - c[1]))
    tissue = 1.0 - _phi(sd_air)

    def truth(v):
        q = v - c
        dd = np.sqrt(q[:, 0] ** 2 + q[:, 2] ** 2)
        dist = np.abs(dd - R)
        use = (dist < NEAR_MM) & (np.abs(q[:, 1]) < length / 2 - END_MARGIN_MM)
        return _truth_dict(np.full(len(v), 1.0 / R), np.zeros(len(v)), dist, use)

    return Phantom("tube", _to_hu(tissue, noise, seed), tuple(spacing), origin, truth)


def torus(spacing, *, noise=NOISE_HU, seed=0, R=TORUS_R, r=TORUS_r):
    """Air torus (ring radius R in the y-x plane, tube radius r) in tissue."""
    m = 5.0
    lo = np.array([-(r + m), -(R + r + m), -(R + r + m)])
    origin, shape = _grid(lo, -lo, spacing)
    z, y, x = _coords(origin, shape, spacing)
    c = OFFSET
    tissue = np.empty(shape, np.float64)
    Y, X = np.meshgrid(y - c[1], x - c[2], indexing="ij")
    rho = np.sqrt(Y**2 + X**2)
    for k, zk in enumerate(z):  # slice by slice: the volume is large
        d = np.sqrt((rho - R) ** 2 + (zk - c[0]) ** 2)
        tissue[k] = 1.0 - _phi(r - d)

    def truth(v):
        q = v - c
        rr = np.sqrt(q[:, 1] ** 2 + q[:, 2] ** 2) - R
        d = np.sqrt(rr**2 + q[:, 0] ** 2)
        cosv = rr / d
        k1, k2 = _sorted_k(np.full(len(v), 1.0 / r), cosv / (R + r * cosv))
        dist = np.abs(d - r)
        return _truth_dict(k1, k2, dist, dist < NEAR_MM)

    return Phantom("torus", _to_hu(tissue, noise, seed), tuple(spacing), origin, truth)


def cap(R, spacing, *, noise=NOISE_HU, seed=0):
    """Polyp cap: a tissue ball of radius R whose centre is R/2 above a flat wall (y < 0).

    The cap rises 1.5 R into the air and meets the wall at 120 degrees from its apex; only
    the cap within 90 degrees of the apex (at least R/2 above the wall) is scored, where the
    truth is k1 = k2 = -1/R.
    """
    half = R + 10.0 + FRAME_MM
    lo = np.array([-(R + 8.0), -5.0, -half])
    hi = np.array([R + 8.0, 1.5 * R + 8.0 + FRAME_MM, half])
    origin, shape = _grid(lo, hi, spacing)
    z, y, x = _coords(origin, shape, spacing)
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    c = OFFSET + np.array([0.0, 0.5 * R, 0.0])
    r = np.sqrt((Z - c[0]) ** 2 + (Y - c[1]) ** 2 + (X - c[2]) ** 2)
    wall = _phi(OFFSET[1] - Y)
    tissue = _union(_blurred_ball(r, R), wall, _phi(_frame_sd(Y, X, lo, hi)))

    def truth(v):
        q = v - c
        d = np.linalg.norm(q, axis=1)
        k = np.full(len(v), -1.0 / R)
        use = (np.abs(d - R) < NEAR_MM) & (q[:, 1] >= 0.0)  # within 90 degrees of the apex
        return _truth_dict(k, k, np.abs(d - R), use)

    return Phantom(f"cap{R:g}", _to_hu(tissue, noise, seed), tuple(spacing), origin, truth)


def _fold_sd(Z, Y, rho=FOLD_RHO, height=FOLD_HEIGHT):
    """Signed distance (positive in tissue) of wall (y < 0) plus fold (|z| <= rho, rounded top)."""
    yc = height - rho
    slab = np.where(Y <= yc, rho - np.abs(Z), rho - np.sqrt(Z**2 + (Y - yc) ** 2))
    return np.maximum(-Y, slab)


def fold(spacing, *, noise=NOISE_HU, seed=0, rho=FOLD_RHO, height=FOLD_HEIGHT):
    """A thin fold: wall at y < 0 with a 2*rho thick slab rising to y = height, along x."""
    half_x = 22.0
    lo = np.array([-15.0, -5.0, -half_x])
    hi = np.array([15.0, height + 8.0 + FRAME_MM, half_x])
    origin, shape = _grid(lo, hi, spacing)
    c = OFFSET
    part = _supersampled(lambda Z, Y, X: _fold_sd(Z - c[0], Y - c[1], rho, height), origin, shape, spacing)
    z, y, x = _coords(origin, shape, spacing)
    Y, X = np.meshgrid(y, x, indexing="ij")
    tissue = _union(part, _phi(_frame_sd(Y, X, lo, hi))[None])
    yc = height - rho

    def truth(v):
        q = v - c
        dz, dy = q[:, 0], q[:, 1] - yc
        ang = np.degrees(np.arctan2(np.abs(dz), dy))  # 0 at the apex
        dist = np.abs(np.sqrt(dz**2 + dy**2) - rho)
        use = (ang <= CREST_DEG) & (dist < NEAR_MM) & (np.abs(q[:, 2]) < half_x - FRAME_MM - END_MARGIN_MM)
        return _truth_dict(np.zeros(len(v)), np.full(len(v), -1.0 / rho), dist, use)

    name = "fold" if rho == FOLD_RHO else f"fold{2 * rho:g}"
    return Phantom(name, _to_hu(tissue, noise, seed), tuple(spacing), origin, truth)


def _rotation():
    a, b = np.radians(25.0), np.radians(35.0)
    rz = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    return rz @ ry


def ellipsoid_closest(q, axes, iters=60):
    """Closest points on the ellipsoid sum(x_i^2 / a_i^2) = 1 to body-frame points ``q`` (V, 3).

    Lagrange condition x_i = q_i a_i^2 / (a_i^2 + t); t is the root of
    sum q_i^2 a_i^2 / (a_i^2 + t)^2 = 1 on t > -min a_i^2 (Newton, safeguarded by bisection).
    """
    a2 = np.asarray(axes, float) ** 2
    q = np.asarray(q, float)
    lo = np.full(len(q), -a2.min() + 1e-12)
    hi = np.full(len(q), np.linalg.norm(q, axis=1) * np.sqrt(a2.max()) + 1.0)
    t = np.zeros(len(q))
    for _ in range(iters):
        d = a2 + t[:, None]
        g = np.sum(q**2 * a2 / d**2, axis=1) - 1.0
        dg = -2.0 * np.sum(q**2 * a2 / d**3, axis=1)
        lo = np.where(g > 0, t, lo)
        hi = np.where(g <= 0, t, hi)
        tn = t - g / dg
        t = np.where((tn > lo) & (tn < hi), tn, 0.5 * (lo + hi))
    return q * a2 / (a2 + t[:, None])


def implicit_curvature(grad, hess):
    """Lumen-convention principal curvatures of level sets of I (tissue high, I increasing into
    tissue) from its gradient (V, 3) and Hessian (V, 3, 3): eigenvalues of t^T Hess t / |g| on
    the tangent plane (the normal into the air is -g/|g|)."""
    gn = np.linalg.norm(grad, axis=1)
    n = grad / gn[:, None]
    a = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    e1 = np.cross(a, n)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    T = np.stack([e1, e2], axis=2)  # (V, 3, 2)
    S = np.swapaxes(T, 1, 2) @ hess @ T / gn[:, None, None]
    w = np.linalg.eigvalsh(S)
    return w[:, 1], w[:, 0]


def ellipsoid(spacing, *, noise=NOISE_HU, seed=0, axes=ELLIPSOID_AXES):
    """Tissue ellipsoid with semi-axes ``axes`` (mm), rotated, in air inside a tissue frame."""
    amax = max(axes)
    half = amax + 8.0 + FRAME_MM
    lo, hi = np.array([-(amax + 4.0), -half, -half]), np.array([amax + 4.0, half, half])
    origin, shape = _grid(lo, hi, spacing)
    c = OFFSET
    rot = _rotation()  # body = rot.T @ (p - c)
    a = np.asarray(axes, float)

    def sd(Z, Y, X):
        p = np.stack([Z - c[0], Y - c[1], X - c[2]], -1) @ rot  # row-vector form of rot.T @ p
        F = np.sum((p / a) ** 2, -1)
        gF = np.sqrt(np.sum((2 * p / a**2) ** 2, -1)) + 1e-12
        return (1.0 - F) / gF  # first-order signed distance, positive inside

    part = _supersampled(sd, origin, shape, spacing)
    z, y, x = _coords(origin, shape, spacing)
    Y, X = np.meshgrid(y, x, indexing="ij")
    tissue = _union(part, _phi(_frame_sd(Y, X, lo, hi))[None])

    def truth(v):
        q = (v - c) @ rot
        p = ellipsoid_closest(q, a)
        dist = np.linalg.norm(q - p, axis=1)
        # I = 1 - sum p_i^2 / a_i^2: tissue high inside; curvature is rotation invariant
        grad = -2.0 * p / a**2
        hess = np.broadcast_to(np.diag(-2.0 / a**2), (len(p), 3, 3))
        k1, k2 = implicit_curvature(grad, hess)
        return _truth_dict(k1, k2, dist, dist < NEAR_MM)

    return Phantom("ellipsoid", _to_hu(tissue, noise, seed), tuple(spacing), origin, truth)


def make_phantom(name, grid, noise, seed=0):
    """Phantom ``name`` (see ``PHANTOMS``) on grid ``"aniso"`` or ``"iso"``."""
    sp = GRIDS[grid] if isinstance(grid, str) else tuple(grid)
    if name.startswith("sphere"):
        return sphere(float(name[len("sphere") :]), sp, noise=noise, seed=seed)
    if name.startswith("cap"):
        return cap(float(name[len("cap") :]), sp, noise=noise, seed=seed)
    if name.startswith("fold") and name != "fold":  # "fold2": 2 mm thick
        return fold(sp, noise=noise, seed=seed, rho=float(name[4:]) / 2)
    return {"tube": tube, "torus": torus, "fold": fold, "ellipsoid": ellipsoid}[name](
        sp, noise=noise, seed=seed
    )


# ---- scoring -----------------------------------------------------------------------------------


def surface_and_targets(ph):
    """The project's mesh/normals of a phantom and the scored vertices with their truth."""
    surf = prepare_surface(ph.hu, spacing=ph.spacing, origin=ph.origin)
    tr = ph.truth(surf["verts"])
    seeds = np.flatnonzero(tr["use"])
    truth = {k: v[seeds] for k, v in tr.items() if k != "use"}
    return surf, seeds, truth


def score(est, truth, *, iso_H=np.nan):
    """Error statistics of one estimator's output (dict of (S,) arrays) against the truth."""
    out = {"n": len(truth["H"])}
    finite = np.isfinite(est["H"]) & np.isfinite(est["k1"]) & np.isfinite(est["k2"])
    out["nan_frac"] = 1.0 - finite.mean()
    out["stage2_frac"] = float(np.mean(est["stage"] == 2)) if "stage" in est else np.nan
    for k in ("H", "k1", "k2"):
        e = np.abs(est[k] - truth[k])[finite]
        out[f"med_d{k}"] = float(np.median(e)) if e.size else np.nan
        out[f"p95_d{k}"] = float(np.percentile(e, 95)) if e.size else np.nan
    rel = (np.abs(est["H"] - truth["H"]) / np.abs(truth["H"]))[finite]
    out["med_rel_H"] = float(np.median(rel)) if rel.size else np.nan
    # signed, relative to the true H: > 0 means the surface reads more curved than it is
    bias = ((est["H"] - truth["H"]) / truth["H"])[finite]
    out["bias_rel_H"] = float(np.median(bias)) if bias.size else np.nan
    # NaN counts as a wrong sign: the vertex is lost to detection
    out["sign_ok"] = float(np.mean(np.sign(np.nan_to_num(est["H"])) == np.sign(truth["H"])))
    out["med_rel_H_iso"] = (
        float(np.median(np.abs(est["H"][finite] - iso_H) / abs(iso_H)))
        if np.isfinite(iso_H) and finite.any()
        else np.nan
    )
    si = sphericity_index(est["k1"], est["k2"])
    out["si_gt_1.2"] = float(np.mean(si > 1.2))  # NaN SI is not > 1.2
    # ridge-like: SI > 1.2, or SI undefined because k1 >= 0 > k2 (not elliptic: never a polyp)
    ridge = (si > 1.2) | (np.nan_to_num(est["k1"], nan=-1) >= 0) & (np.nan_to_num(est["k2"]) < 0)
    out["ridge_like"] = float(np.mean(ridge))
    # what the candidate filter would keep: H in the -8..-1 cm^-1 window and SI <= 1.2
    Hc = 10.0 * est["H"]
    out["polyp_like"] = float(np.mean((Hc >= -8.0) & (Hc <= -1.0) & (si <= 1.2)))
    return out


def run_case(name, grid, noise, methods=METHODS, seed=0):
    """Rows (one per method) for one phantom/grid/noise combination."""
    ph = make_phantom(name, grid, noise, seed)
    surf, seeds, truth = surface_and_targets(ph)
    if len(seeds) < 20:
        raise ValueError(f"{name} on {grid}: only {len(seeds)} vertices near the target surface")
    rows = []
    for m in methods:
        t0 = time.perf_counter()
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
        dt = time.perf_counter() - t0
        row = {
            "phantom": name,
            "grid": grid,
            "noise_hu": noise,
            "method": m,
            "n_verts_mesh": len(surf["verts"]),
            "vert_dist_med": float(np.median(truth["dist"])),
            **score(est, truth, iso_H=ph.iso_H),
            "seconds": dt,
        }
        if "psf_sigma" in est:  # adaptive-psf: the PSF sigma it measured (truth: PSF_MM)
            row["psf_sigma_mm"] = float(est["psf_sigma"][0])
        rows.append(row)
    return rows


COLUMNS = (
    "phantom",
    "grid",
    "noise_hu",
    "method",
    "n",
    "n_verts_mesh",
    "vert_dist_med",
    "nan_frac",
    "stage2_frac",
    "med_dH",
    "p95_dH",
    "med_dk1",
    "p95_dk1",
    "med_dk2",
    "p95_dk2",
    "med_rel_H",
    "bias_rel_H",
    "med_rel_H_iso",
    "sign_ok",
    "si_gt_1.2",
    "ridge_like",
    "polyp_like",
    "seconds",
)


def write_csv(rows, path, columns=COLUMNS):
    if any("psf_sigma_mm" in r for r in rows):
        columns = (*columns, "psf_sigma_mm")
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in r.items()})


def read_csv(path, columns=COLUMNS, first_numeric=4):
    """Rows of a CSV written by :func:`write_csv`; columns from ``first_numeric`` on are floats."""
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k in (*columns[first_numeric:], "psf_sigma_mm"):
            if r.get(k) not in (None, ""):
                r[k] = float(r[k])
    return rows


def markdown(rows, *, noise=NOISE_HU, grid="aniso", folds=False):
    """One line per phantom and method at one grid / noise level (folds: crest SI table)."""
    sel = [
        r
        for r in rows
        if float(r["noise_hu"]) == noise and r["grid"] == grid and r["phantom"].startswith("fold") == folds
    ]
    if folds:
        lines = [
            "| phantom | method | n | med / p95 \\|ΔH\\| | med / p95 \\|Δk2\\| | NaN "
            "| SI > 1.2 | ridge-like | polyp-like |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in sel:
            lines.append(
                f"| {r['phantom']} | {r['method']} | {int(r['n'])} "
                f"| {r['med_dH']:.3f} / {r['p95_dH']:.3f} "
                f"| {r['med_dk2']:.3f} / {r['p95_dk2']:.3f} "
                f"| {100 * r['nan_frac']:.0f} % | {100 * r['si_gt_1.2']:.0f} % "
                f"| {100 * r['ridge_like']:.0f} % | {100 * r['polyp_like']:.0f} % |"
            )
        return "\n".join(lines)
    lines = [
        "| phantom | method | n | med / p95 \\|ΔH\\| | med / p95 \\|Δk1\\| "
        "| med / p95 \\|Δk2\\| | med rel. H | bias H | sign ok |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sel:
        lines.append(
            f"| {r['phantom']} | {r['method']} | {int(r['n'])} "
            f"| {r['med_dH']:.4f} / {r['p95_dH']:.4f} | {r['med_dk1']:.4f} / {r['p95_dk1']:.4f} "
            f"| {r['med_dk2']:.4f} / {r['p95_dk2']:.4f} | {100 * r['med_rel_H']:.1f} % "
            f"| {100 * r['bias_rel_H']:+.1f} % | {100 * r['sign_ok']:.1f} % |"
        )
    return "\n".join(lines)


def summary_table(rows, metric, methods=METHODS, fmt="{:.1f}", scale=100.0):
    """Compact table: one column per method, one line per phantom/grid/noise."""
    keys = []
    for r in rows:
        k = (r["phantom"], r["grid"], float(r["noise_hu"]))
        if k not in keys:
            keys.append(k)
    lines = [
        "| phantom | grid | noise | " + " | ".join(methods) + " |",
        "|---|---|---|" + "---|" * len(methods),
    ]
    for k in keys:
        vals = {r["method"]: r[metric] for r in rows if (r["phantom"], r["grid"], float(r["noise_hu"])) == k}
        cells = [fmt.format(scale * vals[m]) if m in vals else "" for m in methods]
        lines.append(f"| {k[0]} | {k[1]} | {k[2]:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phantoms = [p for p in PHANTOMS if any(r["phantom"] == p for r in rows)]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(15, 4.5), sharey=True)
    for ax, grid in zip(axes, ("aniso", "iso"), strict=True):
        w = 0.8 / len(methods)
        for j, m in enumerate(methods):
            vals = []
            for p in phantoms:
                v = [
                    r["med_rel_H"]
                    for r in rows
                    if r["phantom"] == p
                    and r["method"] == m
                    and r["grid"] == grid
                    and float(r["noise_hu"]) == NOISE_HU
                ]
                vals.append(100 * v[0] if v else np.nan)
            ax.bar(np.arange(len(phantoms)) + (j - len(methods) / 2 + 0.5) * w, vals, w, label=m)
        ax.axhline(5.0, color="k", lw=0.8, ls="--")
        ax.set_xticks(np.arange(len(phantoms)), phantoms)
        ax.set_yscale("log")
        ax.set_title(
            f"median relative error of H, {grid} grid {GRIDS[grid]} mm, noise {NOISE_HU:g} HU", fontsize=9
        )
    axes[0].set_ylabel("median |ΔH| / |H| (%)")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/figures")
    ap.add_argument("--quick", action="store_true", help="aniso grid with noise only")
    ap.add_argument("--phantoms", default=",".join(PHANTOMS))
    ap.add_argument("--methods", default=",".join(METHODS), help="estimator names")
    ap.add_argument("--tag", default="phantoms", help="output names accuracy_<tag>.{csv,png}")
    ap.add_argument("--from-csv", action="store_true", help="only print tables / replot")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / f"accuracy_{args.tag}.csv"
    if args.from_csv:
        rows = read_csv(csv_path)
    else:
        rows = []
        grids = ("aniso",) if args.quick else ("aniso", "iso")
        noises = (NOISE_HU,) if args.quick else (NOISE_HU, 0.0)
        t_all = time.perf_counter()
        for name in args.phantoms.split(","):
            for grid in grids:
                for noise in noises:
                    t0 = time.perf_counter()
                    rr = run_case(name, grid, noise, methods=args.methods.split(","))
                    rows += rr
                    print(
                        f"{name} {grid} noise={noise:g}: {rr[0]['n']} scored vertices, "
                        f"{time.perf_counter() - t0:.1f} s",
                        flush=True,
                    )
        print(f"total {time.perf_counter() - t_all:.0f} s")
        write_csv(rows, csv_path)
    plot(rows, out / f"accuracy_{args.tag}.png")
    for grid in ("aniso", "iso"):
        for folds in (False, True):
            print(f"\n### {grid}, noise {NOISE_HU:g} HU{', fold crests' if folds else ''}\n")
            print(markdown(rows, grid=grid, folds=folds))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for metric, title in (
        ("med_rel_H", "median relative error of H (%)"),
        ("sign_ok", "sign of H correct (%)"),
        ("si_gt_1.2", "SI > 1.2 (%)"),
        ("polyp_like", "polyp-like: H in -8..-1 cm^-1 and SI <= 1.2 (%)"),
    ):
        print(f"\n### {title}\n")
        print(summary_table(rows, metric, methods=methods))


if __name__ == "__main__":
    main()
