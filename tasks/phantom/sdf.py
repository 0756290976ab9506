"""Distance-like fields of the phantom's shapes (negative inside, about Lipschitz 1, mm).

Used by the anatomy (fold heights where polyps sit) and by the rendering, on arrays of points
``qz, qy, qx`` in the anatomy frame.
"""

from __future__ import annotations

import math

import numpy as np


def ellipsoid_sdf(u, v, w, a, b, c):
    """Distance-like field of an axis-aligned ellipsoid (exact on the surface, ~Lipschitz 1)."""
    k0 = np.sqrt((u / a) ** 2 + (v / b) ** 2 + (w / c) ** 2)
    k1 = np.sqrt((u / a**2) ** 2 + (v / b**2) ** 2 + (w / c**2) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def capsule_sdf(pz, py, px, a, b, radius):
    """Distance to the segment a-b minus ``radius``; p components are arrays."""
    ab = b - a
    l2 = float(ab @ ab)
    t = ((pz - a[0]) * ab[0] + (py - a[1]) * ab[1] + (px - a[2]) * ab[2]) / l2
    t = np.clip(t, 0.0, 1.0)
    dz = pz - (a[0] + t * ab[0])
    dy = py - (a[1] + t * ab[1])
    dx = px - (a[2] + t * ab[2])
    return np.sqrt(dz * dz + dy * dy + dx * dx) - radius


def prim_sdf(prim, qz, qy, qx):
    """Field of one primitive (:mod:`.geometry`)."""
    if prim["type"] == "column":  # elliptic cylinder along z between z0 and z1 (flat ends)
        f = ellipsoid_sdf(qx - prim["x"], qy - prim["y"], np.zeros_like(qx), prim["rx"], prim["ry"], 1.0)
        return np.maximum(f, np.maximum(prim["z0"] - qz, qz - prim["z1"]))
    if prim["type"] == "ellipsoid":
        c, r = prim["c"], prim["r"]
        return ellipsoid_sdf(qz - c[0], qy - c[1], qx - c[2], *r)
    return capsule_sdf(qz, qy, qx, np.asarray(prim["a"]), np.asarray(prim["b"]), prim["r"])


def prims_sdf(prims, qz, qy, qx):
    """Field of the union of primitives."""
    f = None
    for p in prims:
        g = prim_sdf(p, qz, qy, qx)
        f = g if f is None else np.minimum(f, g)
    return f


def fold_height(fold_h, phi, phi0, arc, wamp=0.0, wfreq=0.0, wph=0.0):
    """Fold height over its arc: tapered ends, a crest that rises and falls (knobs)."""
    x = np.mod(phi - phi0, 2 * np.pi) / arc
    inside = (x > 0) & (x < 1)
    xc = np.clip(x, 0, 1)
    prof = np.sqrt(np.clip(np.sin(np.pi * xc), 0, 1)) * (1.0 + wamp * np.sin(wfreq * np.pi * xc + wph))
    return np.where(inside, fold_h * prof, 0.0)


def stool_sdf(st, qz, qy, qx):
    """Field of a stool ball: a sphere with four smooth random lobes."""
    c = st["centre"]
    vz, vy, vx = qz - c[0], qy - c[1], qx - c[2]
    rho = np.sqrt(vz * vz + vy * vy + vx * vx)
    inv = 1.0 / np.maximum(rho, 1e-6)
    scale = 1.0
    for e, a in st["lobes"]:
        cosang = (vz * e[0] + vy * e[1] + vx * e[2]) * inv
        scale = scale + a * np.exp((cosang - 1.0) / 0.3)
    return (rho - st["radius_mm"] * scale) / 1.3  # /1.3: keep it roughly Lipschitz-1


def polyp_sdf(p, qz, qy, qx, pose=None):
    """Field of a polyp (or fatty bump) on the wall: a head on a stalk, or an ellipsoidal cap.

    ``pose`` (the dataset's, :func:`..dataset.polyp_poses`) turns a pedunculated head towards
    gravity; without it the anatomy's axis is used.
    """
    b = [float(v) for v in p["base"]]
    if pose is not None:
        n, t1, t2 = ([float(v) for v in pose[k]] for k in ("axis", "t1", "t2"))
    else:
        n, t1, t2 = ([float(v) for v in p[k]] for k in ("normal", "t1", "t2"))
    D = p["diameter_mm"]
    vz, vy, vx = qz - b[0], qy - b[1], qx - b[2]
    w = vz * n[0] + vy * n[1] + vx * n[2]
    u = vz * t1[0] + vy * t1[1] + vx * t1[2]
    v = vz * t2[0] + vy * t2[1] + vx * t2[2]
    if p["shape"] == "pedunculated":
        hc = p["stalk_mm"] + p["head_c_mm"]
        head = ellipsoid_sdf(u, v, w - hc, D / 2, D / 2, p["head_c_mm"])
        stalk = capsule_sdf(w, u, v, np.array([-2.0, 0, 0]), np.array([hc, 0, 0]), p["stalk_radius_mm"])
        return np.minimum(head, stalk)
    # cap of an ellipsoid: height h above the wall plane, footprint diameter D on it
    h = p["height_mm"]
    e = 0.5 * h
    cc = h + e
    a = (D / 2) / math.sqrt(1 - (e / cc) ** 2)
    f = ellipsoid_sdf(u, v, w + e, a, a, cc)
    for lu, lv, lr in p.get("lobules", ()):
        # a lobule: a ball centred half its radius under the cap's surface
        lw = _cap_height(lu, lv, a, cc, e) - 0.5 * lr
        f = np.minimum(f, np.sqrt((u - lu) ** 2 + (v - lv) ** 2 + (w - lw) ** 2) - lr)
    return f


def _cap_height(u, v, a, cc, e):
    """Height above the wall plane of the ellipsoid cap at footprint point (u, v)."""
    t = max(0.0, 1.0 - (u * u + v * v) / (a * a))
    return cc * math.sqrt(t) - e
