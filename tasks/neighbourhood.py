"""Mesh edge graph and per-vertex sampling neighbourhoods (docs/methods.md §d).

The patch methods fit a surface to the vertices near each seed vertex. This
module finds those vertices over the mesh's edge graph:

- :func:`pseudo_geodesic_neighbourhood`: the seed paper's pseudo-geodesic
  distance (PGD) breadth-first search, exactly as its pseudo-code (§2.2.2);
- :func:`geodesic_neighbourhood`: exact edge-graph (Dijkstra) distance;
- :func:`euclidean_ball_neighbourhood`: a BFS kept inside the Euclidean ball.

All three are compiled with numba, run over many seeds in one call, and
release the GIL, so a thread pool (``n_jobs``) or Dask threads run them in
parallel. Results are a pure function of the geometry: neighbours are visited
by increasing edge length, ties by position, never by vertex index, so any
relabelling of the vertices, any face order and any submesh with a halo wide
enough for the radius gives the same neighbourhoods.

References
----------
.. [1] A. Huang, R. M. Summers, A. K. Hara, "Surface curvature estimation for
   automatic colonic polyp detection", Proc. SPIE 5746, Medical Imaging 2005.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np

from . import validate

__all__ = [
    "Neighbourhoods",
    "PreparedGraph",
    "prepare_graph",
    "mesh_adjacency",
    "pseudo_geodesic_neighbourhood",
    "geodesic_neighbourhood",
    "euclidean_ball_neighbourhood",
    "neighbourhood_sizes",
    "truncate_neighbourhoods",
    "seed_batches",
    "iter_neighbourhoods",
]


@dataclass(frozen=True)
class Neighbourhoods:
    """Neighbourhoods of S seed vertices in CSR form.

    Attributes
    ----------
    indptr : (S + 1,) int64
        Seed ``k``'s neighbours are ``indices[indptr[k]:indptr[k + 1]]``.
    indices : (nnz,) int64
        Vertex indices; each seed's list starts with the seed itself.
    distance : (nnz,) float64
        Distance from the seed in mm (PGD, geodesic or Euclidean, depending on
        the function that made it); 0 for the seed itself.
    seeds : (S,) int64
        The seed vertices.
    """

    indptr: np.ndarray
    indices: np.ndarray
    distance: np.ndarray
    seeds: np.ndarray

    def __len__(self) -> int:
        return int(self.seeds.shape[0])

    @property
    def sizes(self) -> np.ndarray:
        """(S,) int64: number of vertices in each neighbourhood (seed included)."""
        return np.diff(self.indptr)

    def neighbours(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Vertex indices and distances of the ``k``-th seed's neighbourhood."""
        a, b = self.indptr[k], self.indptr[k + 1]
        return self.indices[a:b], self.distance[a:b]

    def truncate(self, m: int) -> Neighbourhoods:
        """The first ``m`` vertices of each neighbourhood (see :func:`truncate_neighbourhoods`)."""
        return truncate_neighbourhoods(self, m)


# ----------------------------------------------------------------------------
# adjacency


@numba.njit(cache=True, nogil=True)
def _adjacency_kernel(faces, n_vertices):
    f = faces.shape[0]
    deg = np.zeros(n_vertices + 1, np.int64)
    for t in range(f):
        for c in range(3):
            a = faces[t, c]
            b = faces[t, (c + 1) % 3]
            if a != b:
                deg[a + 1] += 1
                deg[b + 1] += 1
    start = np.cumsum(deg)  # upper-bound rows, duplicates included
    fill = start[:-1].copy()
    raw = np.empty(start[-1], np.int64)
    for t in range(f):
        for c in range(3):
            a = faces[t, c]
            b = faces[t, (c + 1) % 3]
            if a != b:
                raw[fill[a]] = b
                fill[a] += 1
                raw[fill[b]] = a
                fill[b] += 1
    indptr = np.zeros(n_vertices + 1, np.int64)
    out = 0
    for v in range(n_vertices):
        lo = start[v]
        hi = start[v + 1]
        # rows are short (about 12 entries with duplicates): insertion sort
        for i in range(lo + 1, hi):
            x = raw[i]
            j = i - 1
            while j >= lo and raw[j] > x:
                raw[j + 1] = raw[j]
                j -= 1
            raw[j + 1] = x
        prev = -1
        for i in range(lo, hi):
            x = raw[i]
            if x != prev:
                raw[out] = x  # out <= i, so compaction in place is safe
                out += 1
                prev = x
        indptr[v + 1] = out
    return indptr, raw[:out].copy()


def mesh_adjacency(faces, n_vertices):
    """Undirected edge graph of a triangle mesh, in CSR form.

    Parameters
    ----------
    faces : (F, 3) int array
        Triangles as vertex indices.
    n_vertices : int
        Number of vertices V (vertices in no face get an empty row).

    Returns
    -------
    indptr : (V + 1,) int64
    indices : (E2,) int64
        Vertex ``v``'s neighbours are ``indices[indptr[v]:indptr[v + 1]]``,
        sorted ascending, without duplicates or self-loops; every edge appears
        in both directions.

    Examples
    --------
    >>> indptr, indices = mesh_adjacency([[0, 1, 2], [2, 1, 3]], 4)
    >>> indices[indptr[1]:indptr[2]].tolist()
    [0, 2, 3]
    """
    n_vertices = _check_count(n_vertices, "n_vertices")
    faces = validate.faces3(faces, n_vertices)
    return _adjacency_kernel(faces, n_vertices)


# ----------------------------------------------------------------------------
# compiled searches
#
# Each kernel runs seeds[s0:] into preallocated buffers and returns
# (s, pos, need): s seeds done, pos output entries used, need = 0 when all
# seeds are done, or 1 / 2 when the output / heap buffer is too small for
# seed s. The driver then grows that buffer and restarts seed s, so the inner
# loops never reallocate (a growing buffer inside the loop was 4x slower).
# Stamps hold a number unique to each seed attempt (counter[0]), so they are
# never cleared. elen[e] is the length of CSR edge e (_scan_graph).


@numba.njit(cache=True, nogil=True)
def _pgd_kernel(
    verts,
    indptr,
    indices,
    seeds,
    s0,
    radius,
    max_size,
    counter,
    elen,
    stamp,
    where,
    best,
    heap_d,
    heap_v,
    out_ptr,
    out_idx,
    out_dist,
    pos0,
):
    """The paper's PGD pseudo-code; Σ doubles as the FIFO queue."""
    # unsigned indices: numba then skips negative-index wraparound, ~1.8x faster
    one = np.uint64(1)
    zero = np.uint64(0)
    cap = np.uint64(out_idx.shape[0])
    limit = np.uint64(max_size)
    pos = np.uint64(pos0)
    for s in range(s0, seeds.shape[0]):
        counter[0] += 1
        mark = counter[0]
        start = pos
        if pos + one >= cap:
            return s, start, 1
        p0 = np.uint64(seeds[s])
        out_idx[pos] = p0
        out_dist[pos] = 0.0
        stamp[p0] = mark
        head = pos
        pos += one
        while head < pos and pos - start < limit:
            pi = np.uint64(out_idx[head])
            di = out_dist[head]
            head += one
            lo = np.uint64(indptr[pi])
            hi = np.uint64(indptr[pi + one])
            if pos + (hi - lo) >= cap:
                return s, start, 1
            e = lo
            while e < hi:
                # d_j is computed afresh at each discovery; a rejected p_j
                # stays out of Σ and may be accepted later via another p_i. The row is
                # sorted by edge length: past the first too long, every edge is too long
                dj = di + elen[e]
                if dj >= radius:
                    break
                pj = np.uint64(indices[e])
                old = stamp[pj]
                acc = old != mark
                # branch-free append: write always, advance only on accept
                out_idx[pos] = pj
                out_dist[pos] = dj
                stamp[pj] = mark if acc else old
                pos += one if acc else zero
                e += one
        if pos - start > limit:
            pos = start + limit  # Σ is in BFS order: cut the last expansion
        out_ptr[s + 1] = pos
    return seeds.shape[0], pos, 0


@numba.njit(cache=True, nogil=True)
def _ball_kernel(
    verts,
    indptr,
    indices,
    seeds,
    s0,
    radius,
    max_size,
    counter,
    elen,
    stamp,
    where,
    best,
    heap_d,
    heap_v,
    out_ptr,
    out_idx,
    out_dist,
    pos0,
):
    """BFS accepting a vertex iff ‖q − p0‖ ≤ r: path-independent, so each
    vertex is decided once."""
    one = np.uint64(1)
    zero = np.uint64(0)
    cap = np.uint64(out_idx.shape[0])
    limit = np.uint64(max_size)
    pos = np.uint64(pos0)
    for s in range(s0, seeds.shape[0]):
        counter[0] += 1
        mark = counter[0]
        start = pos
        if pos + one >= cap:
            return s, start, 1
        p0 = np.uint64(seeds[s])
        z0 = verts[p0, 0]
        y0 = verts[p0, 1]
        x0 = verts[p0, 2]
        out_idx[pos] = p0
        out_dist[pos] = 0.0
        stamp[p0] = mark
        head = pos
        pos += one
        while head < pos and pos - start < limit:
            pi = np.uint64(out_idx[head])
            head += one
            lo = np.uint64(indptr[pi])
            hi = np.uint64(indptr[pi + one])
            if pos + (hi - lo) >= cap:
                return s, start, 1
            e = lo
            while e < hi:
                pj = np.uint64(indices[e])
                old = stamp[pj]
                dz = verts[pj, 0] - z0
                dy = verts[pj, 1] - y0
                dx = verts[pj, 2] - x0
                dj = math.sqrt(dz * dz + dy * dy + dx * dx)
                acc = (old != mark) & (dj <= radius)
                out_idx[pos] = pj
                out_dist[pos] = dj
                stamp[pj] = mark
                pos += one if acc else zero
                e += one
        if pos - start > limit:
            pos = start + limit
        out_ptr[s + 1] = pos
    return seeds.shape[0], pos, 0


# ~120 lines: one numba kernel, the per-seed Dijkstra loop nest with its indexed binary heap
# inlined (sift up / sift down on the heap buffers): one loop nest the JIT compiles as one function
@numba.njit(cache=True, nogil=True)
def _dijkstra_kernel(
    verts,
    indptr,
    indices,
    seeds,
    s0,
    radius,
    max_size,
    counter,
    elen,
    stamp,
    where,
    best,
    heap_d,
    heap_v,
    out_ptr,
    out_idx,
    out_dist,
    pos0,
):
    """Dijkstra bounded by r with an indexed binary heap of (distance, vertex).

    Where stamp[v] is this seed's mark, best[v] is v's tentative distance and
    where[v] its heap slot, or -1 once settled. Decrease-key instead of lazy
    deletion: 2x faster, the heap holds each vertex once. Ties pop in the
    geometric order of :func:`_before`, so the result does not depend on the
    vertex numbering.
    """
    one = np.uint64(1)
    zero = np.uint64(0)
    cap = np.uint64(out_idx.shape[0])
    hcap = np.uint64(heap_d.shape[0])
    limit = np.uint64(max_size)
    pos = np.uint64(pos0)
    for s in range(s0, seeds.shape[0]):
        counter[0] += 1
        mark = counter[0]
        start = pos
        p0 = np.uint64(seeds[s])
        stamp[p0] = mark
        best[p0] = 0.0
        heap_d[0] = 0.0
        heap_v[0] = p0
        where[p0] = 0
        n = one
        while n > zero:
            d = heap_d[0]
            v = np.uint64(heap_v[0])
            where[v] = -1
            n -= one
            if n > zero:  # sift the last entry down from the root ("hole" moves)
                xd = heap_d[n]
                xv = np.uint64(heap_v[n])
                i = zero
                while True:
                    c = i + i + one
                    if c >= n:
                        break
                    cd = heap_d[c]
                    cv = np.uint64(heap_v[c])
                    if c + one < n:
                        c2d = heap_d[c + one]
                        c2v = np.uint64(heap_v[c + one])
                        if c2d < cd or (c2d == cd and _before(verts, c2v, cv)):
                            c += one
                            cd = c2d
                            cv = c2v
                    if cd < xd or (cd == xd and _before(verts, cv, xv)):
                        heap_d[i] = cd
                        heap_v[i] = cv
                        where[cv] = i
                        i = c
                    else:
                        break
                heap_d[i] = xd
                heap_v[i] = xv
                where[xv] = i
            if pos + one >= cap:
                return s, start, 1
            out_idx[pos] = v
            out_dist[pos] = d
            pos += one
            if pos - start >= limit:
                break
            lo = np.uint64(indptr[v])
            hi = np.uint64(indptr[v + one])
            if n + (hi - lo) >= hcap:
                return s, start, 2
            e = lo
            while e < hi:
                w = np.uint64(indices[e])
                nd = d + elen[e]
                e += one
                if nd >= radius:
                    continue
                if stamp[w] == mark:
                    slot = where[w]
                    if slot < 0 or best[w] <= nd:
                        continue  # settled, or no shorter
                    i = np.uint64(slot)
                else:
                    stamp[w] = mark
                    i = n
                    n += one
                best[w] = nd
                while i > zero:  # sift up (insert or decrease-key)
                    p = (i - one) >> one
                    pd = heap_d[p]
                    pv = np.uint64(heap_v[p])
                    if nd < pd or (nd == pd and _before(verts, w, pv)):
                        heap_d[i] = pd
                        heap_v[i] = pv
                        where[pv] = i
                        i = p
                    else:
                        break
                heap_d[i] = nd
                heap_v[i] = w
                where[w] = i
        out_ptr[s + 1] = pos
    return seeds.shape[0], pos, 0


def _search(kernel, verts, indptr, indices, elen, seeds, radius, max_size, guess, heap=0):
    """Run a kernel over all seeds; guess (entries per seed) and heap (0: the
    kernel needs no heap) are the first buffer sizes, grown as needed."""
    n_v = verts.shape[0]
    n_s = seeds.shape[0]
    counter = np.zeros(1, np.int64)
    # int32 graph and stamps when they fit: ~10 % faster (less cache traffic)
    st_type = indices.dtype if n_s < 2**30 else np.int64
    stamp = np.zeros(n_v, st_type)
    where = np.empty(n_v if heap else 0, st_type)
    best = np.empty(n_v if heap else 0, np.float64)
    heap_d = np.empty(heap, np.float64)
    heap_v = np.empty(heap, np.int64)
    # a small first buffer: the first overflow comes early and is cheap to
    # copy, and sizes the rest from the seeds done so far
    cap = max(1, guess * min(n_s, 256))
    out_ptr = np.zeros(n_s + 1, np.int64)
    out_idx = np.empty(cap, np.int64)
    out_dist = np.empty(cap, np.float64)
    s, pos = 0, 0
    while True:
        s, pos, need = kernel(
            verts,
            indptr,
            indices,
            seeds,
            s,
            radius,
            max_size,
            counter,
            elen,
            stamp,
            where,
            best,
            heap_d,
            heap_v,
            out_ptr,
            out_idx,
            out_dist,
            pos,
        )
        if need == 0:
            break
        if need == 1:
            per_seed = pos / s if s else 2.0 * guess
            new = max(out_idx.shape[0] * 3 // 2, int(pos + 1.2 * per_seed * (n_s - s)) + 4 * guess + 1024)
            out_idx = _grown(out_idx, new, pos)
            out_dist = _grown(out_dist, new, pos)
        else:
            if not heap:
                raise RuntimeError("kernel asked for a heap it was not given")
            new = 2 * heap_d.shape[0]
            heap_d = np.empty(new, np.float64)
            heap_v = np.empty(new, np.int64)
    # views: the unused tail was never touched, so it costs address space only
    return out_ptr, out_idx[:pos], out_dist[:pos]


def _grown(a, n, used):
    b = np.empty(n, a.dtype)
    b[:used] = a[:used]
    return b


# ----------------------------------------------------------------------------
# input checks and the public searches


def _check_count(n, name):
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {n!r}")
    return int(n)


def _check_seeds(seeds, n_v):
    if seeds is None:
        return np.arange(n_v, dtype=np.int64)
    seeds = np.asarray(seeds)
    if seeds.ndim != 1:
        raise ValueError(f"seeds must be a 1-D array of vertex indices, got shape {seeds.shape}")
    if seeds.size and not np.issubdtype(seeds.dtype, np.integer):
        raise ValueError(f"seeds must be integer vertex indices, got dtype {seeds.dtype}")
    seeds = np.ascontiguousarray(seeds, dtype=np.int64)
    if seeds.size and (seeds.min() < 0 or seeds.max() >= n_v):
        raise ValueError(f"seeds must be vertex indices in [0, {n_v})")
    return seeds


def _prepare(verts, indptr, indices):
    """Checked arrays, geometrically ordered rows, edge lengths, mean edge length.

    One compiled pass over the graph does the checks and the rest: this runs on
    every call, so it is kept cheap (about 40 ms for 0.6 M vertices, 3.7 M edges).
    Every row of the returned graph is sorted by edge length, ties by the
    neighbour's position (:func:`_before`): the searches visit neighbours in that
    order, so no result depends on how the vertices are numbered or on the order
    of the input rows. The caller's arrays are not modified.
    """
    verts = np.ascontiguousarray(validate.points3(verts, name="verts"))
    n_v = verts.shape[0]
    indptr = np.ascontiguousarray(indptr, dtype=np.int64)
    indices = np.ascontiguousarray(indices, dtype=np.int64)
    if indptr.ndim != 1 or indptr.shape[0] != n_v + 1:
        raise ValueError(f"indptr must have shape (V + 1,) = ({n_v + 1},), got {indptr.shape}")
    if indices.ndim != 1 or indptr[0] != 0 or indptr[-1] != indices.shape[0]:
        raise ValueError("indptr must start at 0 and end at len(indices), indices be 1-D")
    elen = np.empty(indices.shape[0], np.float64)
    # int32 copy when it fits: the searches run ~10 % faster on it
    small = n_v < 2**31 - 1
    ordered = np.empty(indices.shape[0], np.int32 if small else np.int64)
    seen = np.zeros(n_v, np.int64)
    problem, total = _scan_graph(verts, indptr, indices, elen, ordered, seen)
    if problem == 1:
        raise ValueError("indptr must be non-decreasing")
    if problem == 2:
        raise ValueError(f"indices must be vertex indices in [0, {n_v})")
    if problem == 3:
        raise ValueError("a row of indices lists a neighbour twice (use mesh_adjacency)")
    mean_edge = total / elen.size if elen.size else 1.0
    return verts, indptr, ordered, elen, mean_edge


@numba.njit(cache=True, nogil=True)
def _before(verts, a, b):
    """True when vertex a comes before b in the geometric order: (z, y, x)
    lexicographic; the index decides only between coincident vertices."""
    for c in range(3):
        if verts[a, c] != verts[b, c]:
            return verts[a, c] < verts[b, c]
    return a < b


@numba.njit(cache=True, nogil=True)
def _scan_graph(verts, indptr, indices, elen, ordered, seen):
    n_v = verts.shape[0]
    for v in range(n_v):
        if indptr[v + 1] < indptr[v]:
            return 1, 0.0
    total = 0.0
    for v in range(n_v):
        zi = verts[v, 0]
        yi = verts[v, 1]
        xi = verts[v, 2]
        lo = indptr[v]
        hi = indptr[v + 1]
        for e in range(lo, hi):
            j = indices[e]
            if j < 0 or j >= n_v:
                return 2, 0.0
            if seen[j] == v + 1:
                return 3, 0.0
            seen[j] = v + 1
            dz = zi - verts[j, 0]
            dy = yi - verts[j, 1]
            dx = xi - verts[j, 2]
            d = math.sqrt(dz * dz + dy * dy + dx * dx)
            total += d
            # insertion sort by (edge length, position): rows hold about 6 entries
            k = e
            while k > lo and (elen[k - 1] > d or (elen[k - 1] == d and _before(verts, j, ordered[k - 1]))):
                elen[k] = elen[k - 1]
                ordered[k] = ordered[k - 1]
                k -= 1
            elen[k] = d
            ordered[k] = j
    return 0, total


@dataclass(frozen=True)
class PreparedGraph:
    """A checked edge graph with geometrically ordered rows and edge lengths (:func:`prepare_graph`)."""

    parts: tuple


def prepare_graph(verts, indptr, indices) -> PreparedGraph:
    """Check a mesh graph and order its rows once, for many searches on the same mesh.

    Every search below does this on each call (about 65 ms on a 280 000-vertex mesh); code
    that searches one mesh in many seed blocks passes the result as ``graph=`` instead.
    """
    return PreparedGraph(_prepare(verts, indptr, indices))


def _run(kernel, verts, indptr, indices, radius_mm, seeds, max_size, n_jobs, prepared=None):
    # iter_neighbourhoods and graph= pass _prepare's output once for all batches
    if isinstance(prepared, PreparedGraph):
        prepared = prepared.parts
    verts, indptr, indices, elen, mean_edge = prepared or _prepare(verts, indptr, indices)
    seeds = _check_seeds(seeds, verts.shape[0])
    radius = float(radius_mm)
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius_mm must be a positive finite number, got {radius_mm!r}")
    if max_size is None:
        limit = np.iinfo(np.int64).max
    else:
        limit = _check_count(max_size, "max_size")
        if limit < 1:
            raise ValueError(f"max_size must be at least 1 (the seed), got {max_size!r}")
    n_jobs = _check_count(n_jobs, "n_jobs")
    if n_jobs < 1:
        raise ValueError(f"n_jobs must be at least 1, got {n_jobs}")
    n_jobs = min(n_jobs, max(1, seeds.shape[0] // 256))
    # first buffer guess: about the ball's vertex count, from the mean edge length
    guess = min(int(min(4096, 4.5 * radius * radius / mean_edge**2)) + 16, limit)
    heap = 1024 if kernel is _dijkstra_kernel else 0

    def search(block):
        return _search(kernel, verts, indptr, indices, elen, block, radius, limit, guess, heap)

    if n_jobs == 1:
        ptr, idx, dist = search(seeds)
    else:
        # contiguous seed blocks, joined in order: same result for any n_jobs
        with ThreadPoolExecutor(n_jobs) as pool:
            parts = list(pool.map(search, np.array_split(seeds, n_jobs)))
        offsets = np.cumsum([0] + [p[1].shape[0] for p in parts])
        ptr = np.concatenate(
            [parts[0][0][:1]] + [p[0][1:] + o for p, o in zip(parts, offsets[:-1], strict=True)]
        )
        idx = np.concatenate([p[1] for p in parts])
        dist = np.concatenate([p[2] for p in parts])
    return Neighbourhoods(indptr=ptr, indices=idx, distance=dist, seeds=seeds)


def pseudo_geodesic_neighbourhood(
    verts, indptr, indices, radius_mm, *, seeds=None, max_size=None, n_jobs=1, graph=None
):
    """Pseudo-geodesic distance (PGD) neighbourhoods, the seed paper's BFS.

    For each seed p0, exactly the paper's pseudo-code (§2.2.2): d0 = 0, put p0
    in Σ and in a FIFO queue; while the queue is not empty, pop p_i and, for
    every neighbour p_j of p_i (nearest first; the paper leaves this order open,
    and visiting by index would make Σ depend on the vertex numbering) that is
    not in Σ, compute
    d_j = d_i + ‖p_i − p_j‖; if d_j < r, put p_j in Σ and push it. A vertex
    discovered but rejected (d_j ≥ r) is not in Σ, so it can be discovered
    again, and accepted, via another vertex. A vertex's distance is fixed
    when it joins Σ; it is an upper bound of the edge-graph geodesic distance.

    Parameters
    ----------
    verts : (V, 3) float array
        Vertex positions in mm, (z, y, x).
    indptr, indices : (V + 1,) and (E2,) int arrays
        Edge graph from :func:`mesh_adjacency` (any row order).
    radius_mm : float
        Neighbourhood radius r in mm (> 0).
    seeds : (S,) int array, optional
        Seed vertices; default all vertices in index order.
    max_size : int, optional
        Stop each search once Σ holds this many vertices. The result is the
        first ``max_size`` of the full neighbourhood (same as
        :func:`truncate_neighbourhoods`), only faster.
    n_jobs : int, default 1
        Threads; seeds are split into contiguous blocks, so the result does
        not depend on ``n_jobs``.
    graph : PreparedGraph, optional
        :func:`prepare_graph` of this same mesh, to skip the per-call checks.

    Returns
    -------
    Neighbourhoods
        Per seed, the vertices of Σ in BFS order (seed first) and their PGD.

    Examples
    --------
    A strip of unit-spaced vertices 0-1-2-3 (a path):

    >>> import numpy as np
    >>> verts = np.array([[0., 0, 0], [0, 0, 1], [0, 0, 2], [0, 0, 3]])
    >>> indptr, indices = np.array([0, 1, 3, 5, 6]), np.array([1, 0, 2, 1, 3, 2])
    >>> nb = pseudo_geodesic_neighbourhood(verts, indptr, indices, 2.5, seeds=[0])
    >>> nb.indices.tolist(), nb.distance.tolist()
    ([0, 1, 2], [0.0, 1.0, 2.0])
    """
    return _run(_pgd_kernel, verts, indptr, indices, radius_mm, seeds, max_size, n_jobs, graph)


def geodesic_neighbourhood(
    verts, indptr, indices, radius_mm, *, seeds=None, max_size=None, n_jobs=1, graph=None
):
    """Exact edge-graph geodesic neighbourhoods (Dijkstra bounded by r).

    The shortest path length over mesh edges d(p0, q); q is kept when
    d < r. Same parameters as :func:`pseudo_geodesic_neighbourhood`.

    Returns
    -------
    Neighbourhoods
        Per seed, vertices sorted by distance (ties by position), seed
        first; ``max_size`` keeps the nearest ones.
    """
    return _run(_dijkstra_kernel, verts, indptr, indices, radius_mm, seeds, max_size, n_jobs, graph)


def euclidean_ball_neighbourhood(
    verts, indptr, indices, radius_mm, *, seeds=None, max_size=None, n_jobs=1, graph=None
):
    """BFS over mesh edges kept inside the Euclidean ball ‖q − p0‖ ≤ r.

    The part of the mesh inside the ball that is edge-connected to the seed
    through the ball: it never jumps across a thin fold, unlike a plain
    radius query. Same parameters as :func:`pseudo_geodesic_neighbourhood`.

    Returns
    -------
    Neighbourhoods
        Per seed, vertices in BFS order (seed first); ``distance`` is the
        Euclidean distance to the seed.
    """
    return _run(_ball_kernel, verts, indptr, indices, radius_mm, seeds, max_size, n_jobs, graph)


# ----------------------------------------------------------------------------
# helpers for the patch fits


def neighbourhood_sizes(nbhd: Neighbourhoods) -> np.ndarray:
    """(S,) int64: number of vertices in each neighbourhood, seed included."""
    return np.diff(nbhd.indptr)


def truncate_neighbourhoods(nbhd: Neighbourhoods, m: int) -> Neighbourhoods:
    """Keep the first ``m`` vertices of each neighbourhood.

    For the PGD this is the paper's sample-size experiment (its Fig. 4): the
    first m vertices in BFS order. Shorter neighbourhoods are kept whole.
    """
    m = _check_count(m, "m")
    sizes = np.diff(nbhd.indptr)
    rank = np.arange(nbhd.indices.shape[0]) - np.repeat(nbhd.indptr[:-1], sizes)
    keep = rank < m
    indptr = np.zeros_like(nbhd.indptr)
    np.cumsum(np.minimum(sizes, m), out=indptr[1:])
    return Neighbourhoods(
        indptr=indptr, indices=nbhd.indices[keep], distance=nbhd.distance[keep], seeds=nbhd.seeds
    )


def seed_batches(seeds, batch_size: int) -> Iterator[np.ndarray]:
    """Split seeds into consecutive batches of at most ``batch_size``.

    Parameters
    ----------
    seeds : int or (S,) int array
        An int n means ``arange(n)``.
    batch_size : int
        Positive batch length.

    Yields
    ------
    (s,) int64 array
        Consecutive slices of the seeds, in order.
    """
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, (bool, np.bool_)):
        seeds = np.arange(_check_count(seeds, "seeds"), dtype=np.int64)
    else:
        seeds = np.asarray(seeds, dtype=np.int64)
        if seeds.ndim != 1:
            raise ValueError(f"seeds must be an int or a 1-D array, got shape {seeds.shape}")
    batch_size = _check_count(batch_size, "batch_size")
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, got {batch_size}")
    for a in range(0, seeds.shape[0], batch_size):
        yield seeds[a : a + batch_size]


_METHODS = {
    "pgd": _pgd_kernel,
    "geodesic": _dijkstra_kernel,
    "ball": _ball_kernel,
}


def iter_neighbourhoods(
    verts, indptr, indices, radius_mm, *, seeds=None, batch_size=20000, method="pgd", max_size=None, n_jobs=1
) -> Iterator[Neighbourhoods]:
    """Neighbourhoods of consecutive seed batches, so memory stays bounded.

    Parameters
    ----------
    verts, indptr, indices, radius_mm, seeds, max_size, n_jobs
        As :func:`pseudo_geodesic_neighbourhood`.
    batch_size : int, default 20000
        Seeds per batch (at r = 5 mm about 100-200 vertices each, 16 bytes per
        vertex: 20000 seeds ≈ 50 MB).
    method : {"pgd", "geodesic", "ball"}
        Which neighbourhood.

    Yields
    ------
    Neighbourhoods
        One per batch, its ``seeds`` the batch.
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {sorted(_METHODS)}, got {method!r}")
    kernel = _METHODS[method]
    prepared = _prepare(verts, indptr, indices)  # once for all batches
    seeds = _check_seeds(seeds, prepared[0].shape[0])
    for batch in seed_batches(seeds, batch_size):
        yield _run(kernel, verts, indptr, indices, radius_mm, batch, max_size, n_jobs, prepared)
