"""View geometry for review pictures: a camera onto a surface patch, CT planes through a point.

Pure numpy, no plotting: the report's figure functions (``workflows/figures.py``) draw what these
functions compute, and the tests check the geometry without a canvas.

- :func:`oblique_view_angles`: matplotlib ``(elev, azim)`` of a camera on the lumen side of a
  surface point, tilted off its normal so that a bump reads as a bump.
- :func:`faces_within`, :func:`mean_normal_near`: the mesh patch around a candidate;
  :class:`MeshPatches` cuts the patches of many candidates out of one mesh without a pass over
  the whole mesh for each.
- :func:`box_around`, :func:`orthogonal_planes`, :func:`square_pixels`, :func:`ct_window`,
  :func:`ring`: axial, coronal and sagittal CT planes through a candidate's centroid, with square
  pixels in mm, a display window and an outline.

Conventions: (z, y, x) order, mm, voxel ``i`` at ``origin + i * spacing`` (docs/internal-api.md).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CTC_WINDOW",
    "oblique_view_angles",
    "faces_within",
    "mean_normal_near",
    "MeshPatches",
    "box_around",
    "orthogonal_planes",
    "square_pixels",
    "ct_window",
    "ring",
]

#: Display window (level, width) in HU for CT colonography 2-D review: air black, the colon
#: wall and polyps light grey, fat darker, tagged material white. A lung-like window, the
#: usual choice for reading the colon wall against gas.
CTC_WINDOW = (-200.0, 1500.0)


def _vec3(v, name):
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers (z, y, x), got {v!r}")
    return a


def oblique_view_angles(normal, *, tilt_deg: float = 35.0) -> tuple[float, float]:
    """Camera angles looking onto a surface point from the lumen, ``tilt_deg`` off its normal.

    Parameters
    ----------
    normal : (3,) array_like of float
        Direction into the lumen at the point, (z, y, x); need not be unit length.
    tilt_deg : float, keyword-only
        Angle between the viewing direction and the normal (0: straight down the normal, where a
        cap looks like a disc).

    Returns
    -------
    elev, azim : float
        Degrees, matplotlib's ``Axes3D.view_init`` convention for plot axes (x, y, z): the camera
        sits along ``(cos e cos a, cos e sin a, sin e)`` from the centre of the view.

    Examples
    --------
    >>> oblique_view_angles((1.0, 0.0, 0.0), tilt_deg=0.0)  # normal along +z: from above
    (90.0, 0.0)
    """
    n = _vec3(normal, "normal")[::-1]  # plot axes are x, y, z
    if not np.linalg.norm(n) > 0:
        raise ValueError("normal must be non-zero")
    if not 0.0 <= tilt_deg < 90.0:
        raise ValueError(f"tilt_deg must be in [0, 90), got {tilt_deg}")
    n = n / np.linalg.norm(n)
    # tilt towards a fixed tangent: the coordinate axis least aligned with n, crossed with n
    t = np.cross(n, np.eye(3)[np.argmin(np.abs(n))])
    d = n + np.tan(np.radians(tilt_deg)) * t / np.linalg.norm(t)
    d /= np.linalg.norm(d)
    elev = float(np.degrees(np.arcsin(np.clip(d[2], -1.0, 1.0))))
    azim = float(np.degrees(np.arctan2(d[1], d[0]))) if abs(d[2]) < 1 - 1e-12 else 0.0
    return elev + 0.0, azim + 0.0


def faces_within(verts, faces, centre, radius_mm: float) -> np.ndarray:
    """Faces whose three vertices lie within ``radius_mm`` of ``centre``.

    Parameters
    ----------
    verts : (V, 3) array_like of float
        Vertices in mm, (z, y, x).
    faces : (F, 3) array_like of int
    centre : (3,) array_like of float
        Point in mm, (z, y, x).
    radius_mm : float
        Positive radius.

    Returns
    -------
    faces : (F', 3) int64 ndarray
        The selected rows of ``faces``, in their order.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError("faces index vertices outside verts")
    if not radius_mm > 0:
        raise ValueError(f"radius_mm must be positive, got {radius_mm}")
    inside = np.linalg.norm(verts - _vec3(centre, "centre"), axis=1) <= radius_mm
    return faces[inside[faces].all(axis=1)]


def mean_normal_near(verts, normals, centre, radius_mm: float = 3.0) -> np.ndarray | None:
    """Unit mean of the vertex normals within ``radius_mm`` of ``centre``; None if none or zero."""
    verts = np.asarray(verts, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != verts.shape or verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts and normals must both be (V, 3), got {verts.shape}, {normals.shape}")
    near = np.linalg.norm(verts - _vec3(centre, "centre"), axis=1) <= radius_mm
    if not near.any():
        return None
    n = normals[near].mean(axis=0)
    norm = np.linalg.norm(n)
    return n / norm if norm > 0 and np.isfinite(norm) else None


class MeshPatches:
    """The parts of one mesh near many points: a report's candidates, each drawn from the mesh
    around it.

    :func:`faces_within` and :func:`mean_normal_near` test every vertex and face of the mesh, a
    few tens of milliseconds per call on a colon of 300 000 vertices, several calls per
    candidate. Here a kd-tree of the vertices and the faces of each vertex are built once
    (about 0.15 s at that size); :meth:`around` then returns the submesh near a point. The two
    functions and :func:`patch_projection` give on it what they give on the whole mesh, bit for
    bit (the distances are recomputed exactly as they compute them, the vertices and faces kept
    in their order).

    Parameters
    ----------
    verts : (V, 3) array_like of float
        Vertices in mm, (z, y, x).
    faces : (F, 3) array_like of int
    """

    def __init__(self, verts, faces):
        from scipy.spatial import cKDTree

        self.verts = np.asarray(verts, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.verts.ndim != 2 or self.verts.shape[1] != 3:
            raise ValueError(f"verts must have shape (V, 3), got {self.verts.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {self.faces.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= len(self.verts)):
            raise ValueError("faces index vertices outside verts")
        if not np.all(np.isfinite(self.verts)):
            raise ValueError("verts must be finite")
        # a plain tree builds in half the time, and queries of a few thousand points are fast
        self._tree = cKDTree(self.verts, balanced_tree=False, compact_nodes=False)
        corner = self.faces.ravel()
        order = np.argsort(corner, kind="stable")  # each vertex's faces, ascending
        self._face_of = order // 3
        self._first = np.searchsorted(corner[order], np.arange(len(self.verts) + 1))

    def around(self, centre, radius_mm: float) -> dict:
        """The vertices within ``radius_mm`` of ``centre`` and the faces among them.

        Returns
        -------
        patch : dict
            ``ids`` (M,) the vertices' indices in the whole mesh (ascending), ``verts`` (M, 3)
            theirs, ``faces`` (F', 3) the faces with all three corners among them, in their
            order in the whole mesh and numbered into ``verts``. Any call of
            :func:`faces_within` or :func:`mean_normal_near` with a radius up to ``radius_mm``
            gives the same faces (renumbered) and the same normal on it as on the whole mesh.
        """
        c = _vec3(centre, "centre")
        if not radius_mm > 0:
            raise ValueError(f"radius_mm must be positive, got {radius_mm}")
        # the tree's ball, a little larger, then the exact test of faces_within
        cand = np.asarray(self._tree.query_ball_point(c, radius_mm * (1 + 1e-9) + 1e-9), dtype=np.int64)
        cand.sort()
        ids = cand[np.linalg.norm(self.verts[cand] - c, axis=1) <= radius_mm]
        lo, hi = self._first[ids], self._first[ids + 1]
        n = hi - lo
        pos = np.repeat(lo - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
        face_ids = np.unique(self._face_of[pos])
        sub = self.faces[face_ids]
        local = np.searchsorted(ids, sub)
        keep = np.all(ids[np.minimum(local, len(ids) - 1)] == sub, axis=1) if len(ids) else np.zeros(0, bool)
        return {"ids": ids, "verts": self.verts[ids], "faces": local[keep]}


def box_around(centre_mm, half_mm: float, *, spacing, origin, shape):
    """Index box of the voxels within ``half_mm`` (per axis) of a point, clipped to the volume.

    Parameters
    ----------
    centre_mm : (3,) array_like of float
        Point in mm, (z, y, x).
    half_mm : float
        Half-size of the box in mm along every axis.
    spacing, origin : (3,) array_like of float
        Voxel size and position of voxel (0, 0, 0), mm.
    shape : (3,) int
        Volume shape.

    Returns
    -------
    lo, hi : (3,) int tuples
        The box ``[lo, hi)``; None, None if the point lies outside the volume.
    centre_idx : (3,) int tuple
        Index of the voxel nearest the point, relative to ``lo``.

    Examples
    --------
    >>> box_around((10.0, 10.0, 10.0), 2.0, spacing=(2, 1, 1), origin=(0, 0, 0), shape=(20, 30, 30))
    ((4, 8, 8), (7, 13, 13), (1, 2, 2))
    """
    c = _vec3(centre_mm, "centre_mm")
    sp = _vec3(spacing, "spacing")
    if np.any(sp <= 0):
        raise ValueError(f"spacing must be positive, got {spacing!r}")
    org = _vec3(origin, "origin")
    shp = np.asarray(shape, dtype=np.int64).reshape(-1)
    if shp.shape != (3,) or np.any(shp < 1):
        raise ValueError(f"shape must be 3 positive integers, got {shape!r}")
    if not half_mm > 0:
        raise ValueError(f"half_mm must be positive, got {half_mm}")
    idx = np.rint((c - org) / sp).astype(np.int64)
    if np.any(idx < 0) or np.any(idx >= shp):
        return None, None, None
    half = np.ceil(half_mm / sp).astype(np.int64)
    lo = np.maximum(idx - half, 0)
    hi = np.minimum(idx + half + 1, shp)
    return tuple(int(v) for v in lo), tuple(int(v) for v in hi), tuple(int(v) for v in idx - lo)


def orthogonal_planes(block, centre_idx):
    """Axial (y, x), coronal (z, x) and sagittal (z, y) planes of a block through one voxel.

    Returns
    -------
    planes : dict
        ``"axial"``, ``"coronal"``, ``"sagittal"`` -> 2-D views of ``block``; rows are the first
        named axis.
    """
    block = np.asarray(block)
    if block.ndim != 3:
        raise ValueError(f"block must be 3-D (z, y, x), got shape {block.shape}")
    k, j, i = (int(v) for v in centre_idx)
    if not (0 <= k < block.shape[0] and 0 <= j < block.shape[1] and 0 <= i < block.shape[2]):
        raise ValueError(f"centre_idx {centre_idx} is outside the block {block.shape}")
    return {"axial": block[k], "coronal": block[:, j, :], "sagittal": block[:, :, i]}


def square_pixels(plane, row_mm: float, col_mm: float, pixel_mm: float | None = None):
    """Nearest-neighbour resampling of a plane to square pixels of ``pixel_mm``.

    Returns
    -------
    out : 2-D ndarray
        Same dtype; pixel ``(r, c)`` shows the input pixel whose centre is nearest to
        ``((r + 0.5) * pixel_mm, (c + 0.5) * pixel_mm)`` mm from the plane's corner.
    scale : (2,) float
        Output pixels per input pixel along rows and columns.
    """
    plane = np.asarray(plane)
    if plane.ndim != 2 or 0 in plane.shape:
        raise ValueError(f"plane must be a non-empty 2-D array, got shape {plane.shape}")
    if not (row_mm > 0 and col_mm > 0):
        raise ValueError(f"pixel sizes must be positive, got {row_mm}, {col_mm}")
    p = min(row_mm, col_mm) if pixel_mm is None else float(pixel_mm)
    if not p > 0:
        raise ValueError(f"pixel_mm must be positive, got {pixel_mm}")
    nr = max(1, int(round(plane.shape[0] * row_mm / p)))
    nc = max(1, int(round(plane.shape[1] * col_mm / p)))
    r = np.minimum(((np.arange(nr) + 0.5) * p / row_mm).astype(np.int64), plane.shape[0] - 1)
    c = np.minimum(((np.arange(nc) + 0.5) * p / col_mm).astype(np.int64), plane.shape[1] - 1)
    return plane[np.ix_(r, c)], (row_mm / p, col_mm / p)


def ct_window(hu, *, level: float = CTC_WINDOW[0], width: float = CTC_WINDOW[1]) -> np.ndarray:
    """HU mapped to grey levels in [0, 1] by a display window (level ± width/2, clipped).

    Examples
    --------
    >>> ct_window(np.array([-1000.0, -200.0, 600.0])).tolist()
    [0.0, 0.5, 1.0]
    """
    if not width > 0:
        raise ValueError(f"width must be positive, got {width}")
    g = (np.asarray(hu, dtype=np.float64) - (level - width / 2.0)) / width
    return np.clip(g, 0.0, 1.0)


def ring(shape, centre_rc, radius_px: float, *, width_px: float = 1.0) -> np.ndarray:
    """Boolean mask of a circle outline (``radius_px ± width_px / 2``) in an image of ``shape``."""
    if not (radius_px > 0 and width_px > 0):
        raise ValueError(f"radius_px and width_px must be positive, got {radius_px}, {width_px}")
    r, c = np.ogrid[: int(shape[0]), : int(shape[1])]
    d = np.hypot(r - float(centre_rc[0]), c - float(centre_rc[1]))
    return np.abs(d - radius_px) <= width_px / 2.0


__all__ += ["patch_projection"]


def patch_projection(verts, faces, centre, normal, radius_mm: float, *, tilt_deg: float = 35.0) -> dict:
    """The mesh patch around a point as a camera on the lumen side sees it (orthographic).

    The camera looks at ``centre`` along ``-w``, with ``w`` the lumen normal tilted by
    ``tilt_deg`` towards the same tangent as :func:`oblique_view_angles`; the image plane is
    spanned by ``u`` (right) and ``v`` (up, the part of the patient's +z not along ``w``, else
    +y). Faces are returned far to near, so drawing them in order hides what is behind.

    Parameters
    ----------
    verts : (V, 3) array_like of float
        Vertices in mm, (z, y, x).
    faces : (F, 3) array_like of int
    centre, normal : (3,) array_like of float
        The point and the direction into the lumen there, (z, y, x).
    radius_mm : float
        Faces with all three vertices within this distance of ``centre`` are kept.
    tilt_deg : float, keyword-only

    Returns
    -------
    view : dict
        ``xy`` (F', 3, 2) triangle corners in the image plane (mm, centre at 0); ``faces``
        (F', 3) the faces drawn, far to near; ``depth`` (F',) towards the camera (mm);
        ``facing`` (F',) cosine between each face's normal and ``w`` (1: facing the camera;
        the sign follows the face winding, so use its absolute value for shading).
    """
    verts = np.asarray(verts, dtype=np.float64)
    c = _vec3(centre, "centre")
    n = _vec3(normal, "normal")
    if not np.linalg.norm(n) > 0:
        raise ValueError("normal must be non-zero")
    if not 0.0 <= tilt_deg < 90.0:
        raise ValueError(f"tilt_deg must be in [0, 90), got {tilt_deg}")
    sel = faces_within(verts, faces, c, radius_mm)
    # in (x, y, z), a right-handed frame, so the picture is not mirrored; the same tangent as
    # oblique_view_angles
    n = n[::-1] / np.linalg.norm(n)
    t = np.cross(n, np.eye(3)[np.argmin(np.abs(n))])
    w = n + np.tan(np.radians(tilt_deg)) * t / np.linalg.norm(t)
    w /= np.linalg.norm(w)
    up = np.array([0.0, 0.0, 1.0]) if abs(w[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    v = up - (up @ w) * w
    v /= np.linalg.norm(v)
    u = np.cross(v, w)  # right x up = towards the camera
    p = (verts[sel] - c)[..., ::-1]  # (F', 3, 3), x, y, z
    depth = (p @ w).mean(axis=1)
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(fn, axis=1)
    facing = np.divide(fn @ w, norm, out=np.zeros(len(sel)), where=norm > 0)
    order = np.argsort(depth, kind="stable")
    xy = np.stack([p @ u, p @ v], axis=-1)
    return {"xy": xy[order], "faces": sel[order], "depth": depth[order], "facing": facing[order]}
