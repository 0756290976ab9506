"""Between the anatomy frame (the supine scan's, mm) and a dataset's physical frame (mm).

A dataset's frame is ``origin + index * spacing``; the prone one is the anatomy turned by ``R``
about ``pivot``, moved to ``pivot_ds`` and deformed by a smooth displacement (sum of sinusoids).
"""

from __future__ import annotations

import numpy as np

__all__ = ["to_dataset_frame", "to_anatomy_frame"]


def to_dataset_frame(spec, q):
    """Anatomy-frame points (N, 3) mm -> the dataset's physical frame (N, 3) mm."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    t = spec["transform"]
    R, piv, piv_ds = np.asarray(t["R"]), np.asarray(t["pivot"]), np.asarray(t["pivot_ds"])
    p0 = (q - piv) @ R.T + piv_ds
    p = p0.copy()
    for _ in range(
        30 if t["deform"] else 0
    ):  # p = p0 + D(p): a contraction, the displacement is smooth and small
        p = p0 + displacement(t["deform"], p[:, 0], p[:, 1], p[:, 2]).T
    return p


def to_anatomy_frame(spec, p):
    """Dataset-frame points (N, 3) mm -> anatomy frame (N, 3) mm."""
    p = np.atleast_2d(np.asarray(p, dtype=np.float64))
    z, y, x = anatomy_coords(spec, p[:, 0], p[:, 1], p[:, 2])
    return np.stack([z, y, x], axis=1)


def displacement(deform, pz, py, px):
    """The prone deformation (3, ...) at dataset-frame points."""
    out = []
    for comp in deform:
        v = 0.0
        for amp, w, ph in comp:
            v = v + amp * np.sin(w[0] * pz + w[1] * py + w[2] * px + ph)
        out.append(v + 0.0 * pz)
    return np.stack(out)


def anatomy_coords(spec, pz, py, px):
    """Anatomy-frame coordinates of dataset-frame coordinate arrays (float32 stays float32)."""
    t = spec["transform"]
    if t["deform"]:
        d = displacement(t["deform"], pz, py, px)
        pz, py, px = pz - d[0], py - d[1], px - d[2]
    R = [[float(v) for v in row] for row in t["R"]]  # python floats keep float32 grids float32
    a = [float(v) for v in t["pivot_ds"]]
    b = [float(v) for v in t["pivot"]]
    vz, vy, vx = pz - a[0], py - a[1], px - a[2]
    # q = R^T v + pivot, written out per element (no BLAS: slab-independent rounding)
    qz = R[0][0] * vz + R[1][0] * vy + R[2][0] * vx + b[0]
    qy = R[0][1] * vz + R[1][1] * vy + R[2][1] * vx + b[1]
    qx = R[0][2] * vz + R[1][2] * vy + R[2][2] * vx + b[2]
    return qz, qy, qx
