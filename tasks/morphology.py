"""Small-footprint binary morphology by shifted array operations.

:mod:`scipy.ndimage`'s binary erosion and dilation visit the structuring element at every
voxel; for the one-voxel boxes and crosses of the mesh stage, a handful of whole-array
shifted ``|`` / ``&`` / ``max`` operations give the same answer 10-20x faster on a
64 x 512 x 512 slab (BENCHMARKS.md, "Cohort speed"). Each function here equals the
:mod:`scipy.ndimage` call named in its docstring bit for bit (tests/test_morphology.py
checks that on random masks).

>>> import numpy as np
>>> m = np.zeros((3, 3, 3), bool); m[1, 1, 1] = True
>>> int(box_max(m, (1, 1, 1)).sum()), int(dilate_cross(m).sum())
(27, 7)
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_max", "erode_cross", "dilate_cross", "bounding_box"]


def _pair(ndim: int, axis: int, k: int) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    """Index tuples (dst, src) with dst[i] = src[i - k] along ``axis`` (k may be negative)."""
    dst, src = [slice(None)] * ndim, [slice(None)] * ndim
    dst[axis] = slice(k, None) if k > 0 else slice(None, k)
    src[axis] = slice(None, -k) if k > 0 else slice(-k, None)
    return tuple(dst), tuple(src)


def box_max(a: np.ndarray, radii) -> np.ndarray:
    """Maximum over a ``(2 r + 1)`` box per axis, outside the array counting as 0.

    Equals ``scipy.ndimage.maximum_filter1d(..., 2 r + 1, mode="constant", cval=0)`` applied
    along each axis in turn; for a bool array that is ``binary_dilation`` with a box of ones.

    Parameters
    ----------
    a : (Z, Y, X) bool or non-negative integer array
    radii : 3 ints >= 0
        Half-widths of the box per axis.

    Returns
    -------
    (Z, Y, X) array of ``a``'s dtype (``a`` itself when every radius is 0).
    """
    if a.dtype.kind == "i" and a.size and a.min() < 0:
        raise ValueError("box_max needs a bool or non-negative array")
    out = a
    for axis, r in enumerate(radii):
        r = int(r)
        if r <= 0 or a.shape[axis] == 0:
            continue
        r = min(r, a.shape[axis] - 1)  # shifts past the far side add nothing
        src, res = out, out.copy()
        for k in range(1, r + 1):
            for kk in (k, -k):
                dst, s = _pair(a.ndim, axis, kk)
                np.maximum(res[dst], src[s], out=res[dst])
        out = res
    return out


def erode_cross(mask: np.ndarray, *, border_value: bool = False) -> np.ndarray:
    """Erosion by the 6-neighbour cross (``ndimage.generate_binary_structure(3, 1)``).

    Equals ``ndimage.binary_erosion(mask, structure=cross, border_value=border_value)``.
    """
    out = mask.copy()
    for axis in range(mask.ndim):
        if mask.shape[axis] == 0:
            continue
        for k in (1, -1):
            dst, s = _pair(mask.ndim, axis, k)
            out[dst] &= mask[s]
            if not border_value:
                # the voxels whose neighbour on this side lies outside the array
                edge = [slice(None)] * mask.ndim
                edge[axis] = slice(0, 1) if k > 0 else slice(-1, None)
                out[tuple(edge)] = False
    return out


def dilate_cross(mask: np.ndarray) -> np.ndarray:
    """Dilation by the 6-neighbour cross: ``ndimage.binary_dilation(mask, structure=cross)``."""
    out = mask.copy()
    for axis in range(mask.ndim):
        for k in (1, -1):
            if mask.shape[axis] < 2:
                continue
            dst, s = _pair(mask.ndim, axis, k)
            out[dst] |= mask[s]
    return out


def bounding_box(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """First and last index per axis of the True voxels (inclusive), or None if there is none.

    ``np.argwhere(mask).min(axis=0)`` / ``.max(axis=0)`` without the (N, 3) index array: one
    ``any`` projection per axis (a tagged slab can hold millions of True voxels).
    """
    lo, hi = [], []
    for axis in range(mask.ndim):
        other = tuple(a for a in range(mask.ndim) if a != axis)
        hit = np.flatnonzero(mask.any(axis=other))
        if len(hit) == 0:
            return None
        lo.append(hit[0])
        hi.append(hit[-1])
    return np.array(lo, dtype=np.int64), np.array(hi, dtype=np.int64)
