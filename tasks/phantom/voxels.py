"""The voxel grid of a slab being rendered, and index boxes around objects on it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .frames import anatomy_coords, to_dataset_frame


@dataclass
class Grid:
    """Global slices ``k0..k1-1`` of a dataset (may exceed the volume: the PSF halo).

    ``pz, py, px``: dataset-frame coordinates (float32, broadcast views, (k1 - k0, ny, nx));
    ``qz, qy, qx``: the same voxels in the anatomy frame (float32, contiguous); ``w``: the
    partial-volume ramp width (mm, the cube root of the voxel volume).
    """

    k0: int
    k1: int
    shp: tuple
    w: float
    pz: np.ndarray
    py: np.ndarray
    px: np.ndarray
    qz: np.ndarray
    qy: np.ndarray
    qx: np.ndarray


def grid(spec, k0, k1) -> Grid:
    """The :class:`Grid` of global slices k0..k1-1 of the dataset ``spec``."""
    _, ny, nx = spec["shape"]
    dz, dy, dx = spec["spacing"]
    oz, oy, ox = spec["origin"]
    w = float(np.cbrt(dz * dy * dx))  # partial-volume ramp width
    shp = (k1 - k0, ny, nx)
    f32 = np.float32
    z1d = oz + dz * np.arange(k0, k1, dtype=np.float64)
    y1d = oy + dy * np.arange(ny, dtype=np.float64)
    x1d = ox + dx * np.arange(nx, dtype=np.float64)
    pz = np.broadcast_to(z1d.astype(f32)[:, None, None], shp)
    py = np.broadcast_to(y1d.astype(f32)[None, :, None], shp)
    px = np.broadcast_to(x1d.astype(f32)[None, None, :], shp)
    qz, qy, qx = anatomy_coords(spec, pz, py, px)
    qz, qy, qx = (np.ascontiguousarray(a) for a in (qz, qy, qx))
    return Grid(k0, k1, shp, w, pz, py, px, qz, qy, qx)


def box(spec, centre_anat, radius, k0, k1):
    """Index box (slab-relative z, y, x slices) around an anatomy-frame sphere, or None."""
    p = to_dataset_frame(spec, centre_anat)[0]
    sp = np.asarray(spec["spacing"])
    org = np.asarray(spec["origin"])
    rad = radius + 1.0
    lo = np.floor((p - rad - org) / sp).astype(int)
    hi = np.ceil((p + rad - org) / sp).astype(int) + 1
    lo[0] -= k0
    hi[0] -= k0
    lim = np.array([k1 - k0, spec["shape"][1], spec["shape"][2]])
    lo = np.clip(lo, 0, lim)
    hi = np.clip(hi, 0, lim)
    if (hi <= lo).any():
        return None
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))


def near_candidates(spec, tree, bound, k0, k1):
    """Flat indices of slab voxels that may lie within ``bound`` of the centreline.

    A coarse global grid (~4 mm) is queried first; a voxel is a candidate when its nearest
    coarse node is within bound + half the coarse cell diagonal (a superset, so the exact query
    on the candidates gives the same answer as querying every voxel).
    """
    nz, ny, nx = spec["shape"]
    sp = spec["spacing"]
    org = spec["origin"]
    st = [max(1, int(round(4.0 / s))) for s in sp]
    half = 0.5 * math.sqrt(sum((a * s) ** 2 for a, s in zip(st, sp, strict=True)))
    maps, nodes = [], []
    for ax, (lo, hi) in enumerate(((k0, k1), (0, ny), (0, nx))):
        node = np.rint(np.arange(lo, hi) / st[ax]).astype(np.int64)
        u, inv = np.unique(node, return_inverse=True)
        maps.append(inv)
        nodes.append(org[ax] + sp[ax] * (u * st[ax]).astype(np.float64))
    cz, cy, cx = np.meshgrid(*nodes, indexing="ij")
    qz, qy, qx = anatomy_coords(spec, cz.ravel(), cy.ravel(), cx.ravel())
    d, _ = tree.query(np.stack([qz, qy, qx], axis=1), distance_upper_bound=bound + half)
    coarse = np.isfinite(d).reshape(cz.shape)
    fine = coarse[np.ix_(*maps)]
    return np.flatnonzero(fine)
