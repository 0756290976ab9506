"""Small geometry helpers of the phantom: random streams, partial volume, frames, primitives.

A *primitive* is a JSON-able dict: ``{"type": "ellipsoid", "c", "r"}`` (axis-aligned, in the
anatomy frame), ``{"type": "capsule", "a", "b", "r"}`` or ``{"type": "column", "z0", "z1", "y",
"x", "ry", "rx"}`` (an elliptic cylinder along z with flat ends).
"""

from __future__ import annotations

import math

import numpy as np


def rng_for(seed, *key) -> np.random.Generator:
    """The random stream of ``key`` (patient, position, ...) under the cohort ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key)))


def ramp(sdf, width):
    """Occupancy of the region sdf < 0 over a voxel of size ``width`` (linear partial volume)."""
    return np.clip(0.5 - sdf / width, 0.0, 1.0)


def lerp(a, b, t):
    return a + (b - a) * t


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perp_basis(n):
    """Two unit vectors completing ``n`` to an orthonormal frame."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = unit(np.cross(n, a))
    return t1, np.cross(n, t1)


def rotation(angle_z, tilt_y, tilt_x):
    """Rotation matrix in (z, y, x) components: about the long axis z, then two small tilts."""
    c, s = math.cos(angle_z), math.sin(angle_z)
    rz = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    c, s = math.cos(tilt_y), math.sin(tilt_y)
    ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # mixes z and x
    c, s = math.cos(tilt_x), math.sin(tilt_x)
    rx = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # mixes z and y
    return rz @ ry @ rx


def _fib_sphere(n=48):
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    az = np.pi * (1.0 + 5**0.5) * i
    return np.stack([np.cos(polar), np.sin(polar) * np.sin(az), np.sin(polar) * np.cos(az)], axis=1)


_SPHERE = _fib_sphere()


def ell(c, r) -> dict:
    """An axis-aligned ellipsoid primitive of centre ``c`` and semi-axes ``r`` (mm)."""
    return {"type": "ellipsoid", "c": [float(v) for v in c], "r": [float(v) for v in r]}


def cap(a, b, r) -> dict:
    """A capsule primitive: the segment a-b thickened by ``r`` (mm)."""
    return {"type": "capsule", "a": [float(v) for v in a], "b": [float(v) for v in b], "r": float(r)}


def prim_points(prim):
    """Sample points of a primitive with the radius each stands for (for clearance tests)."""
    if prim["type"] == "column":  # its outline every 2 mm along z
        z = np.arange(prim["z0"], prim["z1"] + 2.0, 2.0)
        a = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        zz = np.repeat(z, len(a))
        yy = prim["y"] + prim["ry"] * np.tile(np.sin(a), len(z))
        xx = prim["x"] + prim["rx"] * np.tile(np.cos(a), len(z))
        return np.stack([zz, yy, xx], axis=1), np.zeros(len(zz))
    if prim["type"] == "ellipsoid":
        c, r = np.asarray(prim["c"]), np.asarray(prim["r"])
        return np.vstack([c + _SPHERE * r, c]), np.r_[np.zeros(len(_SPHERE)), min(r)]
    a, b = np.asarray(prim["a"]), np.asarray(prim["b"])
    n = max(2, int(np.linalg.norm(b - a) / 2.0) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return a + t * (b - a), np.full(n, prim["r"])


def bound(prims):
    """Centre (list, mm) and radius (mm) of a sphere holding every primitive."""
    pts, rad = zip(*(prim_points(p) for p in prims), strict=True)
    pts, rad = np.vstack(pts), np.concatenate(rad)
    lo, hi = (pts - rad[:, None]).min(axis=0), (pts + rad[:, None]).max(axis=0)
    centre = (lo + hi) / 2
    return centre.tolist(), float(np.linalg.norm(hi - lo) / 2 + 1.0)
