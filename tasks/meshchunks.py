"""Mesh chunks with halos, so patch curvature on a chunk equals the whole mesh's.

Ownership. Every vertex gets one chunk index, an integer, before any chunk is cut
(:func:`balanced_owner`: k-d median splits by vertex count; :func:`grid_owner`: a spatial grid
whose cell index is found by one ``searchsorted`` per axis into one array of edges). The chunks
are then the classes of that index, so each vertex is owned by exactly one chunk by
construction, whatever the origin, spacing or chunk size: no box is ever compared twice with
two differently rounded edges.

Halo. Every vertex of a pseudo-geodesic (or exact geodesic) neighbourhood of radius r around p
lies on an edge path of length < r from p, so every vertex on that path is within Euclidean
distance r of p. A chunk therefore carries all vertices within the bounding box of its own
vertices grown by r (plus a margin), and every face touching one of them, so that each of those
vertices keeps its complete 1-ring. Vertices are relabelled in increasing global order, so the
sorted adjacency, and with it the BFS order, is the same as on the whole mesh.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import validate

__all__ = [
    "MAX_CHUNKS",
    "chunk_count",
    "balanced_owner",
    "grid_owner",
    "split_mesh",
    "merge_chunk_values",
]

# Upper bound on the chunks of one mesh (tasks per estimator per dataset stay <= 20 with the
# merge task); at paper scale (~250k vertices) 16 chunks are ~16k own vertices each.
MAX_CHUNKS = 16


def chunk_count(extent_mm, *, chunk_mm: float, max_chunks: int = MAX_CHUNKS) -> int:
    """Number of mesh chunks for a volume of a given extent: the cells of a ``chunk_mm`` grid.

    Parameters
    ----------
    extent_mm : (3,) float
        Size of the volume in mm, (z, y, x).
    chunk_mm : float
        Edge of the cube one chunk would cover on a spatial grid.
    max_chunks : int
        Upper bound (default :data:`MAX_CHUNKS`).

    Returns
    -------
    int in 1..max_chunks: ``prod(ceil(extent / chunk_mm))``, clipped. It is known before the
    mesh exists, so the graph's task count is fixed when the graph is built.
    """
    ext = np.asarray(extent_mm, dtype=np.float64)
    if ext.shape != (3,) or not np.all(np.isfinite(ext)) or np.any(ext < 0):
        raise ValueError(f"extent_mm must be three non-negative numbers, got {ext.tolist()}")
    if not (math.isfinite(chunk_mm) and chunk_mm > 0):
        raise ValueError(f"chunk_mm must be a positive number, got {chunk_mm}")
    if int(max_chunks) != max_chunks or max_chunks < 1:
        raise ValueError(f"max_chunks must be a positive integer, got {max_chunks}")
    cells = np.prod(np.maximum(1, np.ceil(ext / chunk_mm)).astype(np.float64))
    return int(min(max_chunks, max(1.0, cells)))


def balanced_owner(verts, n_chunks: int) -> np.ndarray:
    """Chunk index of each vertex from k-d median splits, balanced by vertex count.

    The vertex set is cut recursively across the longest side of its bounding box, at the
    position that gives each side its share of chunks times the mean chunk size. Vertices are
    ordered along the cut axis by (coordinate, vertex id), so ties, e.g. a whole plane of
    vertices on one voxel plane, are broken by id and never shared.

    Parameters
    ----------
    verts : (V, 3) float
        Vertex positions, mm.
    n_chunks : int
        Number of chunks, >= 1.

    Returns
    -------
    owner : (V,) int64
        Values in 0..n_chunks-1; chunk c holds ``V // n_chunks`` or one more vertex (chunks are
        empty only when V < n_chunks).
    """
    verts = validate.points3(verts, name="verts", finite=True)  # (the cuts compare coordinates)
    if int(n_chunks) != n_chunks or n_chunks < 1:
        raise ValueError(f"n_chunks must be a positive integer, got {n_chunks}")
    n_chunks = int(n_chunks)
    nv = len(verts)
    # target sizes: the first V % n chunks get one vertex more
    sizes = np.full(n_chunks, nv // n_chunks, dtype=np.int64)
    sizes[: nv % n_chunks] += 1
    owner = np.empty(nv, dtype=np.int64)
    stack = [(np.arange(nv, dtype=np.int64), 0, n_chunks)]  # (vertex ids, first chunk, count)
    while stack:
        ids, first, count = stack.pop()
        if count == 1:
            owner[ids] = first
            continue
        left = count // 2
        n_left = int(sizes[first : first + left].sum())
        if len(ids):
            lo, hi = _bounds(verts, ids)
            axis = int(np.argmax(hi - lo))
            ids = _split_at(ids, verts[ids, axis], n_left)
        stack.append((ids[:n_left], first, left))
        stack.append((ids[n_left:], first + left, count - left))
    return owner


@njit(cache=True, nogil=True)
def _bounds(verts, ids):
    """Per-axis min and max of verts[ids] (ids not empty): (3,), (3,)."""
    lo, hi = verts[ids[0]].copy(), verts[ids[0]].copy()
    for i in ids[1:]:
        for a in range(3):
            lo[a] = min(lo[a], verts[i, a])
            hi[a] = max(hi[a], verts[i, a])
    return lo, hi


@njit(cache=True, nogil=True)
def _chunk_submesh(verts, faces, lo, hi, inside, member, local):
    """One chunk's submesh: its vertex ids (ascending), the vertices in the box [lo, hi] and
    every corner of a face with a corner there, and those faces in submesh indices. One pass
    over the vertices and one over the faces to mark them, one of each to gather; ``inside``,
    ``member`` (V,) bool and ``local`` (V,) int64 are scratch, reused by every chunk."""
    V, F = verts.shape[0], faces.shape[0]
    for i in range(V):
        inside[i] = (
            lo[0] <= verts[i, 0] <= hi[0] and lo[1] <= verts[i, 1] <= hi[1] and lo[2] <= verts[i, 2] <= hi[2]
        )
        member[i] = inside[i]
    m = 0
    for f in range(F):
        a, b, d = faces[f, 0], faces[f, 1], faces[f, 2]
        if inside[a] or inside[b] or inside[d]:
            member[a] = member[b] = member[d] = True
            m += 1
    n = 0
    for i in range(V):
        n += member[i]
    ids = np.empty(n, np.int64)
    n = 0
    for i in range(V):
        if member[i]:
            ids[n] = i
            local[i] = n
            n += 1
    out = np.empty((m, 3), np.int64)
    m = 0
    for f in range(F):
        a, b, d = faces[f, 0], faces[f, 1], faces[f, 2]
        if inside[a] or inside[b] or inside[d]:
            out[m, 0], out[m, 1], out[m, 2] = local[a], local[b], local[d]
            m += 1
    return ids, out


def _split_at(ids: np.ndarray, coord: np.ndarray, n: int) -> np.ndarray:
    """``ids`` (ascending) reordered so that its first ``n`` are the ``n`` first in (coordinate,
    vertex id) order, each part still ascending: the same two sets as a full sort gives, in
    linear time. Of the ids tied at the cut, the first by position are the smallest."""
    if n <= 0 or n >= len(ids):
        return ids
    cut = np.partition(coord, n - 1)[n - 1]  # the n-th smallest coordinate
    below, tied = coord < cut, np.flatnonzero(coord == cut)
    left = below.copy()
    left[tied[: n - int(below.sum())]] = True
    return np.concatenate([ids[left], ids[~left]])


def grid_owner(verts, lo_mm, *, chunk_mm: float, counts) -> np.ndarray:
    """Chunk index of each vertex on a spatial grid of half-open cells.

    The cell edges of each axis are one array, ``lo + chunk_mm * (1..counts-1)``; a vertex's
    cell on that axis is ``searchsorted(edges, v, side="right")``, i.e. cell i is
    [edge[i-1], edge[i]). The outer cells are open-ended. Each vertex gets exactly one cell.

    Parameters
    ----------
    verts : (V, 3) float, mm
    lo_mm : (3,) float
        Lower corner of the grid (e.g. the volume origin).
    chunk_mm : float
        Cell edge.
    counts : (3,) int
        Cells per axis.

    Returns
    -------
    owner : (V,) int64, the flat (C-order) cell index in 0..prod(counts)-1.
    """
    verts = validate.points3(verts, name="verts")
    if not (math.isfinite(chunk_mm) and chunk_mm > 0):
        raise ValueError(f"chunk_mm must be a positive number, got {chunk_mm}")
    counts = np.asarray(counts, dtype=np.int64)
    if counts.shape != (3,) or np.any(counts < 1):
        raise ValueError(f"counts must be three positive integers, got {counts.tolist()}")
    lo = np.asarray(lo_mm, dtype=np.float64)
    cell = np.empty(verts.shape, dtype=np.int64)
    for a in range(3):
        edges = lo[a] + chunk_mm * np.arange(1, counts[a], dtype=np.float64)
        cell[:, a] = np.searchsorted(edges, verts[:, a], side="right")
    return np.ravel_multi_index(tuple(cell.T), tuple(counts)).astype(np.int64)


def split_mesh(verts, faces, owner, *, n_chunks: int, halo_mm: float) -> list[dict]:
    """Cut a mesh into chunks: each chunk's own vertices plus a halo submesh.

    Parameters
    ----------
    verts : (V, 3) float, mm
    faces : (F, 3) int
    owner : (V,) int
        Chunk index of each vertex (:func:`balanced_owner` or :func:`grid_owner`).
    n_chunks : int
        Number of chunks; ``owner`` values must lie in 0..n_chunks-1.
    halo_mm : float
        At least the largest neighbourhood radius.

    Returns
    -------
    list of ``n_chunks`` dicts: ``vertex_ids`` (M,) global ids of the submesh (sorted),
    ``faces`` (Fc, 3) local faces, ``own`` (N,) local indices of the owned vertices,
    ``own_ids`` (N,) their global ids (sorted).
    """
    verts = validate.points3(verts, name="verts", finite=True)  # (the halo boxes compare them)
    faces = validate.faces3(faces, len(verts))
    owner = np.asarray(owner)
    if owner.shape != (len(verts),) or (owner.size and not np.issubdtype(owner.dtype, np.integer)):
        raise ValueError(f"owner must be ({len(verts)},) integers, got {owner.shape} {owner.dtype}")
    if owner.size and (owner.min() < 0 or owner.max() >= n_chunks):
        raise ValueError(f"owner values must lie in 0..{n_chunks - 1}")
    if not halo_mm >= 0:
        raise ValueError(f"halo_mm must be non-negative, got {halo_mm}")
    order = np.argsort(owner, kind="stable")  # ids ascending within each chunk
    bounds = np.searchsorted(owner[order], np.arange(n_chunks + 1))
    inside, member = np.empty(len(verts), bool), np.empty(len(verts), bool)
    local = np.empty(len(verts), dtype=np.int64)  # global -> submesh index, reset per chunk
    chunks = []
    for c in range(n_chunks):
        own_ids = order[bounds[c] : bounds[c + 1]].astype(np.int64)
        if len(own_ids) == 0:
            chunks.append(_empty_chunk())
            continue
        # the halo box is taken around the owned vertices themselves
        lo, hi = _bounds(verts, own_ids)
        vertex_ids, sub_faces = _chunk_submesh(
            verts, faces, lo - halo_mm, hi + halo_mm, inside, member, local
        )
        chunks.append(
            {
                "vertex_ids": vertex_ids,
                "faces": sub_faces,
                "own": local[own_ids],
                "own_ids": own_ids,
            }
        )
    return chunks


def _empty_chunk():
    e = np.zeros(0, dtype=np.int64)
    return {"vertex_ids": e, "faces": np.zeros((0, 3), dtype=np.int64), "own": e, "own_ids": e}


def merge_chunk_values(n_vertices, chunk_ids, chunk_values, *, fill=np.nan):
    """Scatter per-chunk values (owned vertices only) back into global vertex order.

    Parameters
    ----------
    n_vertices : int
    chunk_ids : list of (N_c,) int
        Global ids each chunk reports.
    chunk_values : list of dict of (N_c,) arrays
    fill : float
        Value of float arrays where no chunk reported (never left, as every vertex is checked).

    Returns
    -------
    dict of (n_vertices,) arrays, float keys as float64, integer keys in their own dtype.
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
        n_bad = int(np.count_nonzero(seen != 1))
        raise ValueError(f"mesh chunks do not report every vertex exactly once ({n_bad} of {n_vertices})")
    return out
