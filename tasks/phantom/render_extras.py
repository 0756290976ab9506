"""Rendering what real CT has besides the colon: bone, metal and its streaks, bladder, stomach,
aorta, lungs and small-bowel gas, the table and the field-of-view padding (in place, after the
colon; each structure on its own index box)."""

from __future__ import annotations

import math

import numpy as np

from .geometry import bound, lerp, ramp
from .params import LABELS, LUNG_TEXTURE_HU, STREAKS
from .sdf import ellipsoid_sdf, prim_sdf, prims_sdf
from .voxels import Grid, box

_L = LABELS


def paint_organs(spec, g: Grid, hu, lab):
    """Aorta, bones, prosthesis, bladder, stomach and metal streaks over ``hu`` and ``lab``."""
    ex = spec["patient"]["extras"]
    if ex["aorta"] is not None:
        _aorta(spec, g, hu, lab, ex["aorta"])
    for s in ex["solids"]:
        _solid(spec, g, hu, lab, s)
    if ex["prosthesis"] is not None:
        pro = ex["prosthesis"]
        bx = box(spec, pro["centre"], pro["bound_mm"], g.k0, g.k1)
        if bx is not None:
            f = prims_sdf(pro["parts"], g.qz[bx], g.qy[bx], g.qx[bx])
            hu[bx] = lerp(hu[bx], pro["hu"], ramp(f, g.w))
            lab[bx][f < 0] = _L["metal"]
    if ex["bladder"] is not None:
        _bladder(spec, g, hu, lab, ex["bladder"])
    if ex["stomach"] is not None:
        _stomach(spec, g, hu, lab, ex["stomach"])
    if spec["extras"]["streaks"] is not None:
        _streaks(g, hu, lab, spec["extras"]["streaks"])


def _parts_sdf(spec, prims, bx, g):
    """Union of primitives on the box ``bx``, each evaluated on its own (smaller) box only."""
    f = np.full(g.qz[bx].shape, np.inf, dtype=np.float32)
    lo = np.array([s.start for s in bx])
    for p in prims:
        centre, radius = bound([p])
        pb = box(spec, centre, radius, g.k0, g.k1)
        if pb is None:
            continue
        a = np.maximum([s.start for s in pb], lo)
        b = np.minimum([s.stop for s in pb], [s.stop for s in bx])
        if np.any(b <= a):
            continue
        sub = tuple(slice(int(u), int(v)) for u, v in zip(a, b, strict=True))
        loc = tuple(slice(int(u - o), int(v - o)) for u, v, o in zip(a, b, lo, strict=True))
        f[loc] = np.minimum(f[loc], prim_sdf(p, g.qz[sub], g.qy[sub], g.qx[sub]))
    return f


def _aorta(spec, g, hu, lab, a):
    c, radius = bound(a["parts"])
    bx = box(spec, c, radius, g.k0, g.k1)
    if bx is not None:
        f = prims_sdf(a["parts"], g.qz[bx], g.qy[bx], g.qx[bx])
        hu[bx] = lerp(hu[bx], a["hu"], ramp(f, g.w))
        lab[bx][f < 0] = _L["body"]


def _solid(spec, g, hu, lab, s):
    """A bone (cortex round marrow, vertebral discs) or a calcification."""
    w = g.w
    bx = box(spec, s["centre"], s["bound_mm"], g.k0, g.k1)
    if bx is None:
        return
    f = _parts_sdf(spec, s["parts"], bx, g)
    sub_hu = lerp(hu[bx], s["cortex_hu"], ramp(f, w))
    if s["cortex_mm"] > 0:
        sub_hu = lerp(sub_hu, s["marrow_hu"], ramp(f + s["cortex_mm"], w))
    sub_lab = lab[bx]
    sub_lab[f < 0] = s["label"]
    d = s["discs"]
    if d is not None:
        ph = np.mod(g.qz[bx] - d["z0"], d["period"]) - d["period"] / 2
        disc = np.clip(0.5 - (np.abs(ph) - d["thick"] / 2) / w, 0.0, 1.0)
        sub_hu = lerp(sub_hu, d["hu"], (disc * ramp(f, w)).astype(np.float32))
        sub_lab[(f < 0) & (disc > 0.5)] = _L["body"]
    hu[bx] = sub_hu


def _bladder(spec, g, hu, lab, bl):
    bx = box(spec, bl["centre"], max(bl["radii_mm"]) + 3.0, g.k0, g.k1)
    if bx is None:
        return
    c, r = bl["centre"], bl["radii_mm"]
    f = ellipsoid_sdf(g.qz[bx] - c[0], g.qy[bx] - c[1], g.qx[bx] - c[2], *r)
    hu[bx] = lerp(hu[bx], spec["patient"]["tissue"]["muscle_hu"], ramp(f, g.w))
    hu[bx] = lerp(hu[bx], bl["hu"], ramp(f + bl["wall_mm"], g.w))
    sub = lab[bx]
    sub[f < 0] = _L["body"]
    sub[f + bl["wall_mm"] < 0] = _L["bladder"]


def _stomach(spec, g, hu, lab, st):
    bx = box(spec, st["centre"], max(st["radii_mm"]) + 3.0, g.k0, g.k1)
    if bx is None:
        return
    w = g.w
    c, r = st["centre"], st["radii_mm"]
    f = ellipsoid_sdf(g.qz[bx] - c[0], g.qy[bx] - c[1], g.qx[bx] - c[2], *r)
    level = spec["stomach_level_y_mm"]
    gas = ramp(g.py[bx] - level, w)  # gas above the level (smaller y: away from the table)
    content = lerp(np.float32(st["fluid_hu"]), np.float32(spec["air_hu"]), gas)
    hu[bx] = lerp(hu[bx], spec["patient"]["tissue"]["wall_hu"], ramp(f, w))
    hu[bx] = lerp(hu[bx], content, ramp(f + st["wall_mm"], w))
    sub = lab[bx]
    sub[f < 0] = _L["body"]
    sub[(f + st["wall_mm"] < 0) & (g.py[bx] < level)] = _L["stomach_gas"]


def _streaks(g, hu, lab, sk):
    """Metal streaks in the slices of the prosthesis, on tissue only."""
    pz, py, px = g.pz, g.py, g.px
    z0, z1 = sk["z_range_mm"]
    taper = STREAKS["taper_mm"]  # over a few mm beyond the metal
    zf = np.clip(1.0 - np.maximum(z0 - pz[:, 0, 0], pz[:, 0, 0] - z1) / taper, 0.0, 1.0)
    ks = np.flatnonzero(zf > 0)
    if not len(ks):
        return
    # the pattern is the same in every slice (the metal's axis is close to z): once in 2-D
    yy = py[0, :, :1] - np.float32(sk["centre_yx"][0])
    xx = px[0, :1, :] - np.float32(sk["centre_yx"][1])
    rho = np.sqrt(yy * yy + xx * xx)
    s2 = np.zeros(rho.shape, dtype=np.float32)
    for ang, amp in zip(sk["angles"], sk["amps"], strict=True):
        dline = np.float32(-math.sin(ang)) * yy + np.float32(math.cos(ang)) * xx
        s2 += np.float32(amp) * np.exp(-0.5 * (dline / np.float32(sk["width_mm"])) ** 2)
    s2 *= np.exp(-rho / np.float32(sk["decay_mm"]))
    sub, sl = hu[ks], lab[ks]
    # streaks in tissue only (not in the gas, not in the metal): a reconstruction artefact
    tissue = (sub > -500.0) & (sl != _L["metal"])
    hu[ks] = np.where(tissue, sub + s2[None] * zf[ks, None, None].astype(np.float32), sub)


def paint_other_air(spec, g, hu, lab):
    """Lung bases (textured) and small-bowel gas (in a thin wall), in place."""
    pat = spec["patient"]
    tis = pat["tissue"]
    qz, qy, qx, w = g.qz, g.qy, g.qx, g.w
    for o in pat["other_air"]:
        bx = box(spec, o["centre"], max(o["radii_mm"]) + 4, g.k0, g.k1)
        if bx is None:
            continue
        c, rr = o["centre"], o["radii_mm"]
        f = ellipsoid_sdf(qz[bx] - c[0], qy[bx] - c[1], qx[bx] - c[2], *rr)
        sub = lab[bx]
        if o["kind"] == "lung":
            lung_hu = tis["lung_hu"] + LUNG_TEXTURE_HU * np.sin(0.7 * qx[bx]) * np.sin(
                0.6 * qy[bx] + 0.5 * qz[bx]
            )
            hu[bx] = lerp(hu[bx], lung_hu, ramp(f, w))
        else:
            hu[bx] = lerp(hu[bx], tis["wall_hu"], ramp(f - 1.5, w))
            hu[bx] = lerp(hu[bx], spec["air_hu"], ramp(f, w))
            sub[f - 1.5 < 0] = _L["body"]
        sub[f < 0] = _L["other_air"] if o["kind"] == "lung" else _L["small_bowel_gas"]


def paint_table(spec, hu, lab, py, body_out):
    """The table's shell and foam core outside the body (in place)."""
    t = spec["extras"]["table"]
    d = py - t["top_y_mm"]
    shell = ((d >= 0) & (d < t["shell_mm"])) | ((d >= t["thick_mm"] - t["shell_mm"]) & (d < t["thick_mm"]))
    core = (d >= t["shell_mm"]) & (d < t["thick_mm"] - t["shell_mm"])
    shell = shell & body_out
    core = core & body_out
    hu[shell] = t["shell_hu"]
    hu[core] = t["core_hu"]
    lab[shell | core] = _L["table"]
