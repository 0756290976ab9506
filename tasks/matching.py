"""Supine–prone correspondence of candidates along the colon (issue 11).

A polyp is fixed to the wall and appears at the same place of the colon in both positions;
stool and fluid move with gravity. Each position gets a centreline of its colon lumen with
arclength (:func:`lumen_centreline`, from the wall mesh alone), the two centrelines are
registered along the colon (:func:`register_centrelines`: normalised arclength, a global rigid
fit that absorbs the ~180° turn between supine and prone, refined by nearest points, then a
rigid fit of each stretch of colon to absorb the deformation), and every candidate of one
position is carried into the other and paired with the nearest candidate there
(:func:`match_positions`).

Conventions: positions in mm, (z, y, x) volume frame; mesh normals point into the lumen; the
rectum is the end of the colon with the lowest z (the scan's caudal end, where the rectal tube
enters).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

__all__ = [
    "lumen_grid",
    "lumen_centreline",
    "kabsch",
    "register_centrelines",
    "map_points",
    "match_positions",
    "MATCH_TOLERANCE_MM",
    "MATCH_CAP_MM",
    "MATCH_FEATURES",
]

# candidates.csv columns (storage.results.FEATURE_COLUMNS): 1 when a candidate of the other
# position lies within MATCH_TOLERANCE_MM once carried over, and the distance to the nearest
# one (capped at MATCH_CAP_MM: farther means "no partner", however far)
MATCH_FEATURES = ("matched", "match_distance_mm")
# a pedunculated head swings with gravity by up to ~10 mm; the registration errs by a few mm
MATCH_TOLERANCE_MM = 15.0
MATCH_CAP_MM = 50.0


def lumen_grid(verts, normals, *, grid_mm: float = 3.0, reach_mm: float = 40.0):
    """A coarse lumen mask from the oriented wall mesh.

    A grid voxel is lumen when it lies on the normal side of its nearest wall voxel (the mean
    position and normal of the vertices in it: the sign of an oriented point cloud's distance),
    within ``reach_mm`` of the wall, and holds no vertex itself.

    Parameters
    ----------
    verts, normals : (V, 3) float
        Mesh vertices (mm) and unit normals into the lumen.
    grid_mm : float, keyword-only
        Voxel size of the mask.
    reach_mm : float, keyword-only
        No lumen farther than this from the wall (larger than the widest lumen radius).

    Returns
    -------
    mask : (nz, ny, nx) bool
    origin : (3,) float
        Position (mm) of voxel (0, 0, 0).
    """
    verts = np.asarray(verts, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) == 0:
        raise ValueError(f"verts must be a non-empty (V, 3) array, got shape {verts.shape}")
    if normals.shape != verts.shape:
        raise ValueError(f"normals must have the shape of verts {verts.shape}, got {normals.shape}")
    if not grid_mm > 0:
        raise ValueError(f"grid_mm must be positive, got {grid_mm}")
    origin = verts.min(axis=0) - grid_mm
    shape = tuple(int(v) for v in np.ceil((verts.max(axis=0) + grid_mm - origin) / grid_mm).astype(int) + 1)
    # each wall voxel: the mean position and normal of its vertices
    key = np.floor((verts - origin) / grid_mm).astype(np.int64)
    flat = np.ravel_multi_index(key.T, shape)
    occ_ids, inv = np.unique(flat, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    pos = np.stack([np.bincount(inv, weights=verts[:, k]) for k in range(3)], axis=1) / cnt[:, None]
    nrm = np.stack([np.bincount(inv, weights=normals[:, k]) for k in range(3)], axis=1)
    occ = np.zeros(shape, dtype=bool)
    occ.flat[occ_ids] = True
    # nearest wall voxel of every voxel (exact Euclidean transform on the grid), then the sign
    dist, near = ndimage.distance_transform_edt(~occ, return_indices=True)
    near_flat = np.ravel_multi_index(tuple(near.reshape(3, -1)), shape)
    del near
    slot = np.searchsorted(occ_ids, near_flat)
    centres = origin + np.stack(np.unravel_index(np.arange(occ.size), shape), axis=1) * grid_mm
    side = np.einsum("ij,ij->i", centres - pos[slot], nrm[slot])
    inside = (side > 0) & (dist.ravel() * grid_mm <= reach_mm) & ~occ.ravel()
    return inside.reshape(shape), origin


def _geodesic(costs, start):
    from skimage.graph import MCP_Geometric

    mcp = MCP_Geometric(costs, fully_connected=True)
    cum, _ = mcp.find_costs([tuple(int(i) for i in start)])
    return mcp, cum


def _component_path(mask, grid_mm):
    """Voxel path between the two geodesic extremes of one lumen component, along its middle."""
    dist = ndimage.distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1, 1:-1]
    flat = np.where(mask, 1.0, np.inf)
    # the farthest voxel from anywhere is one end; the farthest from that end is the other
    seed = np.unravel_index(np.argmax(dist), mask.shape)
    _, cum = _geodesic(flat, seed)
    a = np.unravel_index(np.argmax(np.where(np.isfinite(cum), cum, -1)), mask.shape)
    _, cum = _geodesic(flat, a)
    b = np.unravel_index(np.argmax(np.where(np.isfinite(cum), cum, -1)), mask.shape)
    # cheap in the middle of the lumen, dear near the wall: the path keeps to the axis
    medial = np.where(mask, 1.0 / np.maximum(dist, 0.5) ** 2, np.inf)
    mcp, _ = _geodesic(medial, a)
    return np.asarray(mcp.traceback(tuple(int(i) for i in b)), dtype=np.float64)


def _resample(points, step_mm):
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return points[:1], np.zeros(1)
    t = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step_mm)) + 1))
    return np.stack([np.interp(t, s, points[:, k]) for k in range(3)], axis=1), t


def lumen_centreline(
    verts,
    normals,
    *,
    grid_mm: float = 3.0,
    step_mm: float = 2.0,
    min_volume_mm3: float = 20000.0,
    smooth_mm: float = 12.0,
) -> dict:
    """The colon's centreline with arclength, from the rectum to the caecum.

    Each lumen component of :func:`lumen_grid` of at least ``min_volume_mm3`` gets the path
    between its two geodesic extremes along the middle of the lumen; the components (a
    collapsed segment splits the colon) are chained end to end from the one holding the
    lowest-z end (the rectum), each joined at its end nearest the chain's end. The polyline is
    smoothed (a moving average over ``smooth_mm``) and resampled every ``step_mm``; arclength
    runs on across a gap between components (the straight distance).

    Parameters
    ----------
    verts, normals : (V, 3) float
        Wall mesh vertices (mm) and unit normals into the lumen.

    Returns
    -------
    dict
        ``points`` (P, 3) mm and ``s_mm`` (P,) arclength from the rectal end, increasing.

    Raises
    ------
    ValueError
        No lumen component as large as ``min_volume_mm3``.
    """
    mask, origin = lumen_grid(verts, normals, grid_mm=grid_mm)
    lab, n = ndimage.label(mask)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)[1:] * grid_mm**3
    keep = [i + 1 for i in np.argsort(-sizes) if sizes[i] >= min_volume_mm3]
    if not keep:
        raise ValueError(f"no lumen component of at least {min_volume_mm3} mm^3 in the mesh")
    paths = []
    for c in keep:
        sl = ndimage.find_objects((lab == c).astype(np.int8))[0]
        sub = lab[sl] == c
        p = _component_path(sub, grid_mm)
        paths.append(origin + (p + [s.start for s in sl]) * grid_mm)
    # chain: start at the lowest end (the rectum), then always the nearest free end
    ends = [(k, e) for k in range(len(paths)) for e in (0, -1)]
    k0, e0 = min(ends, key=lambda ke: paths[ke[0]][ke[1], 0])
    chain = [paths[k0] if e0 == 0 else paths[k0][::-1]]
    free = set(range(len(paths))) - {k0}
    while free:
        tail = chain[-1][-1]
        k, e = min(
            ((k, e) for k in free for e in (0, -1)), key=lambda ke: np.linalg.norm(paths[ke[0]][ke[1]] - tail)
        )
        chain.append(paths[k] if e == 0 else paths[k][::-1])
        free.remove(k)
    pts = np.concatenate(chain)
    # the voxel path zigzags by a voxel: smooth it (edge-padded moving average) before measuring
    w = max(1, int(round(smooth_mm / grid_mm)))
    if w > 1 and len(pts) > w:
        kern = np.ones(w) / w
        padded = np.pad(pts, ((w // 2, w - 1 - w // 2), (0, 0)), mode="edge")
        pts = np.stack([np.convolve(padded[:, k], kern, mode="valid") for k in range(3)], axis=1)
    points, s = _resample(pts, step_mm)
    return {"points": points, "s_mm": s}


def kabsch(src, dst, weights=None):
    """Rigid transform (R, t) minimising Σ w |R src + t − dst|² (no reflection).

    Parameters
    ----------
    src, dst : (N, 3) float
        Corresponding points.
    weights : (N,) float, optional

    Returns
    -------
    R : (3, 3) float
        Rotation (det +1).
    t : (3,) float
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"src and dst must be (N >= 3, 3) arrays of one shape, got {src.shape}, {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cd - R @ cs


def _curve_at(points, s, at):
    return np.stack([np.interp(at, s, points[:, k]) for k in range(3)], axis=1)


def register_centrelines(
    a_points,
    a_s,
    b_points,
    b_s,
    *,
    window_mm: float = 120.0,
    band: float = 0.15,
    iterations: int = 10,
    min_spread_mm: float = 8.0,
) -> dict:
    """Correspondence of centreline B onto centreline A, and a local rigid map B → A.

    1. Normalised arclength pairs the two curves; a rigid fit of all pairs (:func:`kabsch`)
       absorbs the turn between the positions.
    2. Refinement (``iterations`` times): each A sample takes the nearest point of the moved B
       among the B samples within ``band`` of its normalised arclength (so an adjacent loop
       cannot capture it); the arclength map is kept monotonic; the rigid fit is redone.
    3. Each A sample gets the rigid fit of the pairs within ``window_mm`` of arclength around
       it (the deformation is smooth along the colon); where that stretch of centreline is
       nearly straight (its RMS spread off its main axis below ``min_spread_mm``) the rotation
       about the axis is not determined: the global rotation stands, with the stretch's own
       shift (the centroids' difference).

    Parameters
    ----------
    a_points, b_points : (Pa, 3), (Pb, 3) float
        Centreline samples (mm), from the rectum.
    a_s, b_s : (Pa,), (Pb,) float
        Their arclengths (mm), increasing.

    Returns
    -------
    dict
        ``s_b`` (Pa,) the arclength on B of each A sample; ``R`` (Pa, 3, 3) and ``t`` (Pa, 3)
        the local map x_A = R x_B + t of each A sample's stretch; ``R_global``, ``t_global``;
        ``residual_mm`` (Pa,) the distance of each A sample from its moved B partner.
    """
    a_points, b_points = np.asarray(a_points, float), np.asarray(b_points, float)
    a_s, b_s = np.asarray(a_s, float), np.asarray(b_s, float)
    for name, p, s in (("a", a_points, a_s), ("b", b_points, b_s)):
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3 or s.shape != (len(p),):
            raise ValueError(f"{name}_points must be (P >= 3, 3) with {name}_s (P,)")
        if np.any(np.diff(s) <= 0):
            raise ValueError(f"{name}_s must increase")
    ua = (a_s - a_s[0]) / (a_s[-1] - a_s[0])
    ub = (b_s - b_s[0]) / (b_s[-1] - b_s[0])
    s_b = np.interp(ua, ub, b_s)
    R, t = kabsch(_curve_at(b_points, b_s, s_b), a_points)
    for _ in range(iterations):
        moved = b_points @ R.T + t
        d = np.linalg.norm(a_points[:, None, :] - moved[None, :, :], axis=2)
        d[np.abs(ua[:, None] - ub[None, :]) > band] = np.inf
        s_new = b_s[np.argmin(d, axis=1)]
        # monotonic, and no faster than a factor 2 on either side of the diagonal
        s_b = np.maximum.accumulate(ndimage.median_filter(s_new, size=9, mode="nearest"))
        R, t = kabsch(_curve_at(b_points, b_s, s_b), a_points)
    pb = _curve_at(b_points, b_s, s_b)
    Rl = np.repeat(R[None], len(a_s), axis=0)
    tl = np.repeat(t[None], len(a_s), axis=0)
    for i in range(len(a_s)):
        win = np.abs(a_s - a_s[i]) <= window_mm / 2
        if win.sum() < 5:
            continue
        spread = np.linalg.svd(a_points[win] - a_points[win].mean(axis=0), compute_uv=False)
        if spread[1] / np.sqrt(win.sum()) < min_spread_mm:
            # the roll is not determined: the global rotation, the stretch's own shift
            tl[i] = a_points[win].mean(axis=0) - R @ pb[win].mean(axis=0)
            continue
        Rl[i], tl[i] = kabsch(pb[win], a_points[win])
    resid = np.linalg.norm(np.einsum("pij,pj->pi", Rl, pb) + tl - a_points, axis=1)
    return {"s_b": s_b, "R": Rl, "t": tl, "R_global": R, "t_global": t, "residual_mm": resid}


def map_points(points, a_points, reg):
    """Carry points of position A into position B with the local maps of :func:`register_centrelines`.

    Each point uses the map of its nearest A centreline sample (inverted: x_B = Rᵀ (x_A − t)).

    Parameters
    ----------
    points : (N, 3) float
        Positions in A (mm).
    a_points : (Pa, 3) float
        A's centreline samples (as registered).
    reg : dict
        From :func:`register_centrelines` (B onto A).

    Returns
    -------
    (N, 3) float
        The positions in B.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return points.copy()
    _, i = cKDTree(np.asarray(a_points, float)).query(points)
    R, t = reg["R"][i], reg["t"][i]
    return np.einsum("nji,nj->ni", R, points - t)


def match_positions(
    a_centreline: dict,
    b_centreline: dict,
    a_candidates,
    b_candidates,
    *,
    tolerance_mm: float = MATCH_TOLERANCE_MM,
) -> dict:
    """For every candidate of each position, the nearest candidate of the other one.

    Candidates of A are carried into B (:func:`map_points` with B registered onto A) and
    measured against B's candidates, and the other way round with A registered onto B.

    Parameters
    ----------
    a_centreline, b_centreline : dict
        ``points`` and ``s_mm`` of :func:`lumen_centreline`.
    a_candidates, b_candidates : (Na, 3), (Nb, 3) float
        Candidate positions (mm) in their own position's frame.
    tolerance_mm : float, keyword-only
        ``matched`` when the nearest candidate of the other position is this close.

    Returns
    -------
    dict
        ``a`` and ``b``, each with ``distance_mm`` (N,) (inf when the other position has no
        candidate), ``partner`` (N,) int (the nearest candidate's row, −1 if none) and
        ``matched`` (N,) bool.
    """
    if not tolerance_mm > 0:
        raise ValueError(f"tolerance_mm must be positive, got {tolerance_mm}")
    out = {}
    for name, (src, dst), (cs, cd) in (
        ("a", (a_centreline, b_centreline), (a_candidates, b_candidates)),
        ("b", (b_centreline, a_centreline), (b_candidates, a_candidates)),
    ):
        cs = np.asarray(cs, dtype=np.float64).reshape(-1, 3)
        cd = np.asarray(cd, dtype=np.float64).reshape(-1, 3)
        dist = np.full(len(cs), np.inf)
        partner = np.full(len(cs), -1, dtype=np.int64)
        if len(cs) and len(cd):
            reg = register_centrelines(src["points"], src["s_mm"], dst["points"], dst["s_mm"])
            moved = map_points(cs, src["points"], reg)
            dist, partner = cKDTree(cd).query(moved)
        out[name] = {"distance_mm": dist, "partner": partner, "matched": dist <= tolerance_mm}
    return out
