"""Spatial chunks of a mesh with halos, so patch curvature on a chunk equals the whole mesh's.

Why a halo of one neighbourhood radius is enough: every vertex of a pseudo-geodesic (or exact
geodesic) neighbourhood of radius r around p lies on an edge path of length < r from p, so every
vertex on that path is within Euclidean distance r of p. A chunk therefore carries all vertices
within its box grown by r (plus a margin), and every face touching one of them, so that each of
those vertices keeps its complete 1-ring. Vertices are relabelled in increasing global order, so
the sorted adjacency, and with it the BFS order, is the same as on the whole mesh.
"""

from __future__ import annotations

import numpy as np


def chunk_grid(lo_mm, hi_mm, *, chunk_mm):
    """Boxes of edge ``chunk_mm`` covering [lo_mm, hi_mm] in (z, y, x).

    Returns
    -------
    (C, 2, 3) float array of (lower, upper) corners; the last box on each axis is open-ended
    so that every point inside [lo_mm, hi_mm] falls in exactly one box.
    """
    lo = np.asarray(lo_mm, dtype=np.float64)
    hi = np.asarray(hi_mm, dtype=np.float64)
    if chunk_mm <= 0:
        raise ValueError(f"chunk_mm must be positive, got {chunk_mm}")
    counts = np.maximum(1, np.ceil((hi - lo) / chunk_mm).astype(int))
    boxes = []
    for iz in range(counts[0]):
        for iy in range(counts[1]):
            for ix in range(counts[2]):
                idx = np.array([iz, iy, ix])
                lower = lo + idx * chunk_mm
                upper = lower + chunk_mm
                # open the outer faces so nothing falls off the grid
                lower = np.where(idx == 0, -np.inf, lower)
                upper = np.where(idx == counts - 1, np.inf, upper)
                boxes.append((lower, upper))
    return np.array(boxes, dtype=np.float64).reshape(-1, 2, 3)


def split_mesh(verts, faces, boxes, *, halo_mm):
    """Cut a mesh into chunks: each chunk's own vertices plus a halo submesh.

    Parameters
    ----------
    verts : (V, 3) float, mm
    faces : (F, 3) int
    boxes : (C, 2, 3) float
        From :func:`chunk_grid`; each vertex is owned by the box with lower ≤ v < upper.
    halo_mm : float
        At least the largest neighbourhood radius.

    Returns
    -------
    list of dicts, one per box: ``vertex_ids`` (M,) global ids of the submesh (sorted),
    ``faces`` (Fc, 3) local faces, ``own`` (N,) local indices of the owned vertices,
    ``own_ids`` (N,) their global ids.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    boxes = np.asarray(boxes, dtype=np.float64)
    if halo_mm < 0:
        raise ValueError(f"halo_mm must be non-negative, got {halo_mm}")
    chunks = []
    owned_total = 0
    for lower, upper in boxes:
        own_mask = np.all((verts >= lower) & (verts < upper), axis=1)
        own_ids = np.flatnonzero(own_mask)
        owned_total += len(own_ids)
        if len(own_ids) == 0:
            chunks.append(_empty_chunk())
            continue
        # the halo box is taken around the owned vertices themselves (tighter than the box)
        vlo = verts[own_ids].min(axis=0) - halo_mm
        vhi = verts[own_ids].max(axis=0) + halo_mm
        halo_mask = np.all((verts >= vlo) & (verts <= vhi), axis=1)
        face_keep = halo_mask[faces].any(axis=1)
        sub_faces_global = faces[face_keep]
        vertex_ids = np.unique(np.concatenate([np.flatnonzero(halo_mask), sub_faces_global.ravel()]))
        local = np.searchsorted(vertex_ids, sub_faces_global)
        own = np.searchsorted(vertex_ids, own_ids)
        chunks.append(
            {
                "vertex_ids": vertex_ids,
                "faces": local.astype(np.int64),
                "own": own.astype(np.int64),
                "own_ids": own_ids.astype(np.int64),
            }
        )
    if owned_total != len(verts):
        raise ValueError(f"chunk boxes own {owned_total} of {len(verts)} vertices; boxes must tile space")
    return chunks


def _empty_chunk():
    e = np.zeros(0, dtype=np.int64)
    return {"vertex_ids": e, "faces": np.zeros((0, 3), dtype=np.int64), "own": e, "own_ids": e}


def merge_chunk_values(n_vertices, chunk_ids, chunk_values, *, fill=np.nan):
    """Scatter per-chunk values (owned vertices only) back into global vertex order.

    Parameters
    ----------
    chunk_ids : list of (N_c,) int
        Global ids each chunk reports.
    chunk_values : list of dict of (N_c,) arrays
    """
    keys = sorted({k for vals in chunk_values for k in vals})
    out = {}
    for k in keys:
        sample = next(v[k] for v in chunk_values if k in v)
        dtype = np.asarray(sample).dtype
        if np.issubdtype(dtype, np.floating):
            arr = np.full(n_vertices, fill, dtype=np.float64)
        else:
            arr = np.zeros(n_vertices, dtype=dtype)
        for ids, vals in zip(chunk_ids, chunk_values, strict=True):
            if len(ids):
                arr[ids] = vals[k]
        out[k] = arr
    seen = np.zeros(n_vertices, dtype=np.int64)
    for ids in chunk_ids:
        np.add.at(seen, ids, 1)
    if not np.all(seen == 1):
        raise ValueError("mesh chunks do not report every vertex exactly once")
    return out
