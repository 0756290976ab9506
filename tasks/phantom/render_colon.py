"""Rendering the colon: lumen, wall, folds, polyps, bumps, stool, diverticula, rectal tube, fluid.

The lumen is a signed-distance-like field: distance to the centreline polyline (a KD-tree over
its samples gives distance, arclength and angle in its rotation-minimising frame) minus the local
radius, with folds, polyps, stool and diverticula combined as min/max of their own fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .geometry import lerp, ramp, unit
from .params import AIR_HU, LABELS, STOOL
from .sdf import capsule_sdf, fold_height, polyp_sdf, stool_sdf
from .voxels import Grid, box, near_candidates

_L = LABELS


@dataclass
class Colon:
    """The colon's fields on a slab (float32 (nz, ny, nx) unless said otherwise, mm).

    ``nominal``: distance to the centreline minus the radius (inf far away); ``lumen_fold``: the
    lumen with folds, before objects; ``lumen``: with every object; ``s``: arclength (nan far
    away); ``fold``: the nearest fold's field; ``wall``: the outer wall's field; ``tissue_hu``:
    attenuation of the wall and of the objects on it; ``polyp``, ``stool``: bool masks;
    ``bumps``: (box, mask, label) of each fatty bump; ``tube``: (box, solid, air) fields or None.
    """

    nominal: np.ndarray
    lumen_fold: np.ndarray
    lumen: np.ndarray
    s: np.ndarray
    fold: np.ndarray
    wall: np.ndarray
    tissue_hu: np.ndarray
    polyp: np.ndarray
    stool: np.ndarray
    bumps: list = field(default_factory=list)
    tube: tuple | None = None


def colon(spec, g: Grid) -> Colon:
    """The colon's fields and its objects on the slab ``g``."""
    pat = spec["patient"]
    nominal, lumen_fold, s_f, fold_f = _fields(spec, g)
    c = Colon(
        nominal=nominal,
        lumen_fold=lumen_fold,
        lumen=lumen_fold.copy(),
        s=s_f,
        fold=fold_f,
        wall=nominal - pat["wall_mm"],
        tissue_hu=np.full(g.shp, pat["tissue"]["wall_hu"], dtype=np.float32),
        polyp=np.zeros(g.shp, dtype=bool),
        stool=np.zeros(g.shp, dtype=bool),
    )
    _lesions(spec, g, c)
    _stool(spec, g, c)
    _diverticula(spec, g, c)
    c.tube = _tube(spec, g, c)
    return c


def _fields(spec, g):
    """Nominal distance, lumen with folds, arclength and fold field near the centreline."""
    pat = spec["patient"]
    cl = pat["centreline"]
    r_max = float(cl["r"].max())
    bound = r_max + pat["wall_mm"] + pat["fat_band_mm"] + 1.5
    tree = cKDTree(cl["c"])
    cand = near_candidates(spec, tree, bound, g.k0, g.k1)
    pts = np.stack([g.qz.ravel()[cand], g.qy.ravel()[cand], g.qx.ravel()[cand]], axis=1).astype(np.float64)
    dist, idx = tree.query(pts, distance_upper_bound=bound)
    hit = np.isfinite(dist)
    near = cand[hit]
    i = idx[hit]
    vq = pts[hit] - cl["c"][i]
    del pts
    along = np.einsum("ij,ij->i", vq, cl["tan"][i])
    s = cl["s"][i] + along
    perp = vq - along[:, None] * cl["tan"][i]
    d = np.linalg.norm(perp, axis=1)
    ends = (s < 0) | (s > cl["s"][-1])  # rounded caps at blind ends
    d[ends] = np.linalg.norm(vq[ends], axis=1)
    s = np.clip(s, 0.0, cl["s"][-1])
    phi = np.arctan2(np.einsum("ij,ij->i", perp, cl["n2"][i]), np.einsum("ij,ij->i", perp, cl["n1"][i]))
    r = np.interp(s, cl["s"], cl["r"])
    nominal = d - r
    lumen_n = nominal.copy()
    fold_n = np.full(len(near), np.inf)
    if pat["folds"]:
        fold_n = _fold_field(pat["folds"], s, d, phi, r)
        lumen_n = np.maximum(lumen_n, -fold_n)

    def full(vals, fill):
        a = np.full(g.qz.size, fill, dtype=np.float32)
        a[near] = vals
        return a.reshape(g.shp)

    return full(nominal, np.inf), full(lumen_n, np.inf), full(s, np.nan), full(fold_n, np.inf)


def _fold_field(folds, s, d, phi, r):
    """Field of the nearest fold at points of arclength s, distance d, angle phi, radius r."""
    fs = np.array([f["s_mm"] for f in folds])
    j = np.clip(np.searchsorted(fs, s), 1, len(fs) - 1) if len(fs) > 1 else np.zeros(len(s), int)
    if len(fs) > 1:
        j = np.where(np.abs(s - fs[j - 1]) < np.abs(s - fs[j]), j - 1, j)
    fh = np.array([f["height_mm"] for f in folds])[j]
    ft = np.array([f["thickness_mm"] for f in folds])[j]
    fphi = np.array([f["phi0"] for f in folds])[j]
    farc = np.array([f["arc"] for f in folds])[j]
    wig = np.array([f["wiggle"] for f in folds])[j]
    tilt = np.array([f.get("tilt", [0.0, 0.0]) for f in folds])[j]
    hgt = fold_height(fh, phi, fphi, farc, wig[:, 0], wig[:, 1], wig[:, 2])
    # a tilted fold plane: oblique to the cross-section (and so to thick slices)
    ds_ = s - fs[j] - np.tan(tilt[:, 0]) * d * np.cos(phi - tilt[:, 1])
    rho = r - d  # depth into the lumen from the nominal wall
    hc = hgt - ft / 2
    return np.where(rho <= hc, np.abs(ds_), np.sqrt(ds_**2 + (rho - hc) ** 2)) - ft / 2


def _lesions(spec, g, c):
    """Polyps (in this dataset's pose) and fatty bumps, each on its own index box."""
    pat = spec["patient"]
    qz, qy, qx, w = g.qz, g.qy, g.qx, g.w
    for p in pat["polyps"]:
        pose = spec["polyp_pose"][p["polyp_id"]]
        bx = box(spec, pose["centre"], p["bound_mm"], g.k0, g.k1)
        if bx is None:
            continue
        f = polyp_sdf(p, qz[bx], qy[bx], qx[bx], pose)
        c.lumen[bx] = np.maximum(c.lumen[bx], -f)
        c.tissue_hu[bx] = lerp(c.tissue_hu[bx], p["hu"], ramp(f + 1.0, w))
        c.polyp[bx] |= (f < 0) & (c.lumen_fold[bx] < 0)
    for bp in pat.get("bumps", []):
        bx = box(spec, bp["centre"], bp["bound_mm"], g.k0, g.k1)
        if bx is None:
            continue
        f = polyp_sdf(bp, qz[bx], qy[bx], qx[bx])
        c.lumen[bx] = np.maximum(c.lumen[bx], -f)
        c.tissue_hu[bx] = lerp(c.tissue_hu[bx], bp["hu"], ramp(f + 1.0, w))
        c.bumps.append((bx, (f < 0) & (c.lumen_fold[bx] < 0), bp["label"]))


def _stool(spec, g, c):
    """Stool balls with their air pockets."""
    qz, qy, qx, w = g.qz, g.qy, g.qx, g.w
    for st in spec["stool"]:
        bx = box(spec, st["centre"], st["radius_mm"] * 1.4 + 2.0, g.k0, g.k1)
        if bx is None:
            continue
        f = stool_sdf(st, qz[bx], qy[bx], qx[bx])
        c.lumen[bx] = np.maximum(c.lumen[bx], -f)
        shu = np.full(f.shape, st["hu"], dtype=np.float32)
        for cp, rp in st["pockets"]:
            pk = np.sqrt((qz[bx] - cp[0]) ** 2 + (qy[bx] - cp[1]) ** 2 + (qx[bx] - cp[2]) ** 2) - rp
            shu = lerp(shu, STOOL["pocket_hu"], ramp(pk, w))
        c.tissue_hu[bx] = lerp(c.tissue_hu[bx], shu, ramp(f, w))
        c.stool[bx] |= (f < 0) & (c.lumen_fold[bx] < 0)


def _diverticula(spec, g, c):
    """Diverticula: air pockets through the wall (lumen, and a thinner wall round them)."""
    pat = spec["patient"]
    qz, qy, qx = g.qz, g.qy, g.qx
    for dv in pat["diverticula"]:
        bx = box(spec, dv["centre"], dv["radius_mm"] + pat["wall_mm"] + 2, g.k0, g.k1)
        if bx is None:
            continue
        ctr = dv["centre"]
        f = (
            np.sqrt((qz[bx] - ctr[0]) ** 2 + (qy[bx] - ctr[1]) ** 2 + (qx[bx] - ctr[2]) ** 2)
            - dv["radius_mm"]
        )
        c.lumen[bx] = np.minimum(c.lumen[bx], f)
        c.wall[bx] = np.minimum(c.wall[bx], f - 0.7 * pat["wall_mm"])


def _tube(spec, g, c):
    """The rectal tube (paper scale): its solid pushes the lumen away; (box, solid, air) or None."""
    tube = spec["patient"]["rectal_tube"]
    if tube is None:
        return None
    qz, qy, qx = g.qz, g.qy, g.qx
    tip, out = np.asarray(tube["tip"]), np.asarray(tube["out"])
    mid = (tip + out) / 2
    bx = box(spec, mid, np.linalg.norm(tip - out) / 2 + tube["bulb_mm"] + 2, g.k0, g.k1)
    if bx is None:
        return None
    shaft = capsule_sdf(qz[bx], qy[bx], qx[bx], tip, out, tube["r_out_mm"])
    bulb = np.sqrt((qz[bx] - tip[0]) ** 2 + (qy[bx] - tip[1]) ** 2 + (qx[bx] - tip[2]) ** 2) - tube["bulb_mm"]
    solid = np.minimum(shaft, bulb)
    d_in = unit(out - tip)
    air = capsule_sdf(qz[bx], qy[bx], qx[bx], tip + d_in * (tube["bulb_mm"] + 2), out, tube["r_in_mm"])
    c.lumen[bx] = np.maximum(c.lumen[bx], -solid)
    return bx, solid, air


def fluid(spec, g, c):
    """Lumen content HU (air to fluid occupancy) and the hard fluid mask: a flat level in the
    dataset frame (+y is down), within each pool's stretch of colon."""
    f32 = np.float32
    fluid_occ = np.zeros(g.shp, dtype=f32)
    fluid_hard = np.zeros(g.shp, dtype=bool)
    dy = spec["spacing"][1]
    for pool in spec["pools"]:
        a, bb = pool["s_range_mm"]
        ins = (c.s >= a) & (c.s <= bb)
        lev = pool["level_y_mm"] - g.py
        fluid_occ = np.maximum(fluid_occ, np.where(ins, ramp(lev, dy), f32(0.0)))
        fluid_hard |= ins & (lev < 0)
    return lerp(spec["air_hu"], spec["fluid_hu"], fluid_occ), fluid_hard


def paint(spec, g, c, hu, lab):
    """Pericolic fat, wall, folds, objects and the lumen's content over ``hu``; labels in place."""
    pat = spec["patient"]
    w = g.w
    content, fluid_hard = fluid(spec, g, c)
    hu = lerp(hu, pat["tissue"]["fat_hu"], ramp(c.nominal - pat["wall_mm"] - pat["fat_band_mm"], w))
    lab[c.nominal - pat["wall_mm"] - pat["fat_band_mm"] < 0] = _L["fat"]
    hu = lerp(hu, c.tissue_hu, ramp(c.wall, w))
    lab[c.wall < 0] = _L["wall"]
    lab[(c.fold < 0) & (c.nominal < 0)] = _L["fold"]
    for bx, m, value in c.bumps:
        sub = lab[bx]
        sub[m] = value
    lab[c.polyp] = _L["polyp"]
    lab[c.stool] = _L["stool"]
    hu = lerp(hu, content, ramp(c.lumen, w))
    in_lumen = c.lumen < 0
    lab[in_lumen] = _L["lumen"]
    lab[in_lumen & fluid_hard] = _L["tagged_fluid"] if spec["tagged"] else _L["fluid"]
    return hu


def paint_tube(spec, g, c, hu, lab):
    """The rectal tube's wall and air channel, over everything but the body outline (in place)."""
    if c.tube is None:
        return
    tube = spec["patient"]["rectal_tube"]
    bx, solid, air = c.tube
    hu[bx] = lerp(hu[bx], tube["hu"], ramp(solid, g.w))
    sub = lab[bx]
    sub[solid < 0] = _L["body"]
    hu[bx] = lerp(hu[bx], AIR_HU, ramp(air, g.w))
    sub[air < 0] = _L["other_air"]
