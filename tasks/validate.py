"""The shared input checks of ``tasks/``: one place for each rule and its message.

Every check raises :class:`ValueError` with a one-line message that starts with the argument's
name (``name=``), so a caller's error names what the user passed (``hu``, ``volume``,
``verts_mm``, ...). Each returns the validated array or tuple in the dtype the callers compute
in, so a check and its conversion cannot drift apart.

Examples
--------
>>> from ctc_cad.tasks import validate
>>> validate.spacing3([1.0, 0.7, 0.7])
(1.0, 0.7, 0.7)
>>> validate.faces3([[0, 1, 2]], 2)
Traceback (most recent call last):
    ...
ValueError: faces index vertices outside 0..1
"""

from __future__ import annotations

import numpy as np

__all__ = ["volume3d", "spacing3", "origin3", "points3", "faces3", "per_vertex"]


def volume3d(volume, *, name: str = "volume", numeric: bool = False) -> np.ndarray:
    """A 3-D (z, y, x) array (not copied).

    Parameters
    ----------
    volume : (Z, Y, X) array_like
    name : str, keyword-only
        The argument's name in the message.
    numeric : bool, keyword-only
        Also require a real numeric dtype (integer or float of at most 8 bytes).

    Returns
    -------
    volume : (Z, Y, X) ndarray
    """
    a = np.asarray(volume)
    if a.ndim != 3:
        raise ValueError(f"{name} must be a 3-D (z, y, x) array, got shape {a.shape}")
    if numeric and (a.dtype.kind not in "iuf" or a.dtype.itemsize > 8):
        raise ValueError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    return a


def _three(value, name: str, what: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {what}, got {value!r}") from None
    if v.size != 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return v


def spacing3(spacing, *, name: str = "spacing") -> tuple[float, float, float]:
    """Voxel spacing as 3 positive finite floats (dz, dy, dx), mm."""
    what = "3 positive numbers (dz, dy, dx) in mm"
    s = _three(spacing, name, what)
    if np.any(s <= 0):
        raise ValueError(f"{name} must be {what}, got {spacing!r}")
    return float(s[0]), float(s[1]), float(s[2])


def origin3(origin, *, name: str = "origin") -> tuple[float, float, float]:
    """Position of voxel (0, 0, 0) as 3 finite floats (oz, oy, ox), mm."""
    o = _three(origin, name, "3 finite numbers (oz, oy, ox) in mm")
    return float(o[0]), float(o[1]), float(o[2])


def points3(points, *, name: str = "verts", rows: str = "V", finite: bool = False) -> np.ndarray:
    """An (N, 3) float64 array of points or vectors, (z, y, x).

    Parameters
    ----------
    points : (N, 3) array_like of float
    name, rows : str, keyword-only
        The argument's name and the letter of its row count in the message.
    finite : bool, keyword-only
        Also reject NaN and infinite values.

    Returns
    -------
    points : (N, 3) float64 ndarray (the input itself when it is float64 already)
    """
    try:
        a = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a ({rows}, 3) float array") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape ({rows}, 3), got {a.shape}")
    if finite and not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def faces3(faces, n_vertices: int | None = None, *, name: str = "faces") -> np.ndarray:
    """Triangles as an (F, 3) int64 array of vertex indices in 0..n_vertices-1.

    An empty input of any shape is taken as no faces, (0, 3). ``n_vertices=None`` skips the
    range check.
    """
    f = np.asarray(faces)
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name} must have shape (F, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name} must be integer vertex indices, got dtype {f.dtype}")
    f = np.ascontiguousarray(f, dtype=np.int64)
    if n_vertices is not None and f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"{name} index vertices outside 0..{n_vertices - 1}")
    return f


def per_vertex(
    values, n_vertices: int, *, name: str, like: str = "verts", nonnegative: bool = False
) -> np.ndarray:
    """A (V,) float64 array with one value per vertex of a mesh of ``n_vertices``
    (``nonnegative``: every value also finite and >= 0, as areas are)."""
    a = np.asarray(values, dtype=np.float64)
    if a.shape != (n_vertices,):
        raise ValueError(f"{name} must have shape ({n_vertices},) to match {like}, got {a.shape}")
    if nonnegative and not np.all(np.isfinite(a) & (a >= 0)):
        raise ValueError(f"{name} must be finite and non-negative")
    return a
