"""Polyp candidates from per-vertex surface curvature (Huang, Summers & Hara 2005, §3.1).

The paper's shape filter, in its order:

1. keep vertices whose mean curvature lies in a window (−8 ≤ H ≤ −1 cm⁻¹);
2. cluster the kept vertices over mesh connectivity;
3. keep clusters whose mean sphericity index (Eq. 15) is at most 1.2;
4. drop clusters with fewer than N vertices (the paper sweeps N = 9..16, Fig. 8).

Each cluster also carries its surface area in mm² (``area_mm2``: the sum of the vertex areas of
its vertices, a vertex's area being one third of the area of every face around it, so the
vertex areas of a mesh add up to its area) and the diameter of the hemisphere of that area
(``equivalent_diameter_mm`` = sqrt(2 A / π): a sessile polyp of diameter D whose cap is one
cluster gives D), so the size threshold can be set in mm² (:func:`select_min_area`) as well as in
vertices, which mean a different size at each resolution. Vertices near an open mesh boundary
(where the volume or the field of view cuts the colon, :func:`near_boundary`) can be excluded
from clusters.

Curvature is in mm⁻¹ and in the lumen convention (``docs/internal-api.md``): a polyp bulging
into the air has H < 0 and k2 ≤ k1 < 0. The window is given in cm⁻¹, as in the paper, and
divided by 10 here.

``find_candidates`` keeps every cluster that passes steps 1–3 together with its vertex count
(``min_vertices=1`` by default), so the N sweep is a row filter (:func:`select_min_vertices`)
and needs no recomputation.

Beside the paper's filter the project has a second candidate rule for its detector,
:func:`find_cap_candidates` (rule ``"cap"`` in candidates.csv; the paper's filter is rule
``"paper"``). The paper's window starts at H = −0.1 mm⁻¹ and its SI test is a cluster mean, so
two kinds of polyp never pass it: a flat lesion (raised 1–2.5 mm over 10–15 mm curves at
H ≈ −0.03…−0.07 mm⁻¹) and a small polyp on a fold crest (its vertices join the crest's
cluster, whose mean SI is that of a cylinder). The cap rule tests the sphericity index at each
vertex instead, so a crest never joins a cap, and reaches down to H = −0.03 mm⁻¹ with a
minimum area instead of a vertex count. It finds more spots than the paper's filter; the
classifier sorts them (``docs/classifier.md``).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy import sparse
from scipy.sparse import csgraph

from . import validate
from .types import CANDIDATE_FIELDS, CandidateTable

__all__ = [
    "sphericity_index",
    "find_candidates",
    "find_cap_candidates",
    "CAP_RULE",
    "RULES",
    "is_paper_rule",
    "select_min_vertices",
    "select_min_area",
    "surface_area",
    "vertex_areas",
    "boundary_vertices",
    "near_boundary",
    "equivalent_diameter",
    "candidates_to_rows",
    "candidate_rows",
    "detected_rows",
    "classifier_verdict",
    "DETECTION_MIN_VERTICES",
    "CANDIDATE_COLUMNS",
    "ROW_COLUMNS",
]

# Per-candidate columns of the table returned by find_candidates (``labels`` is per vertex).
CANDIDATE_COLUMNS = CANDIDATE_FIELDS

# Columns of the rows made by :func:`candidate_rows`, in the order of candidates.csv: the science
# columns tasks own. storage.results.CANDIDATE_COLUMNS (the file's schema: these, then the feature
# and score columns) may import nothing from tasks and mirrors this; tests/test_results_schema.py
# keeps the two equal.
ROW_COLUMNS = (
    "candidate_id",
    "method",
    "rule",
    "z",
    "y",
    "x",
    "n_vertices",
    "mean_H",
    "mean_SI",
    "polyp_id",
    "fp_source",
    "area_mm2",
    "equivalent_diameter_mm",
    "voxel_z",
    "voxel_y",
    "voxel_x",
    "lps_x",
    "lps_y",
    "lps_z",
)

_NAN_SI_RULES = ("cylinder", "exclude")

# candidate rules (candidates.csv column ``rule``): the paper's filter and the project's cap rule
RULES = ("paper", "cap")
# The cap rule's constants. H window to −0.3 cm⁻¹ (a 14 mm flat lesion raised 2 mm curves at
# −0.5 cm⁻¹ on a straight wall, less on the curved wall of the tube); a vertex is cap-like when
# its SI ≤ 1 (k1 ≥ k2 / 3: between a sphere, 0, and the cylinder, 2); 10 mm² is the top of a
# 4 mm cap (smaller spots of a few vertices are everywhere and carry no shape).
CAP_RULE = {"h_window_cm": (-8.0, -0.3), "si_vertex_max": 1.0, "min_area_mm2": 10.0}

# the candidates the viewer files and the DICOM SR report as "detected": the paper's filter at the
# smallest N of its sweep (Fig. 8, N = 9..16; tasks.evaluation's n_range starts there), until a
# classifier decides (see detected_rows)
DETECTION_MIN_VERTICES = 9


def sphericity_index(k1, k2):
    """Sphericity index SI = 2 (k2 − k1) / (k2 + k1) of the paper's Eq. 15.

    Parameters
    ----------
    k1, k2 : (...) array_like of float
        Principal curvatures in any one unit (mm⁻¹ here), lumen convention, k1 ≥ k2.
        The two are ordered by value internally, so swapped inputs give the same result.

    Returns
    -------
    si : (...) ndarray of float64
        0 for a sphere (k1 = k2), 2 for a cylinder (k1 = 0), values in between for elliptic
        caps. NaN where the index is undefined: outside k2 ≤ k1 ≤ 0 with k2 < 0 (saddles,
        flat or outward-bending surface, the air tube seen from inside) and where either input
        is NaN.

    Notes
    -----
    The paper defines SI for k2 ≤ k1 < 0 and states SI = 2 for a cylinder; the cylinder
    limit k1 = 0 (with k2 < 0) is therefore included. On that domain
    SI = (k1 − k2) / |H| ∈ [0, 2].

    References
    ----------
    .. [1] A. Huang, R. M. Summers, A. K. Hara, "Surface curvature estimation for automatic
       colonic polyp detection", Proc. SPIE 5746 (2005), Eq. 15.

    Examples
    --------
    >>> float(sphericity_index(-0.2, -0.2)), float(sphericity_index(0.0, -0.5))
    (0.0, 2.0)
    """
    a = np.asarray(k1, dtype=np.float64)
    b = np.asarray(k2, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"k1 and k2 must have the same shape, got {a.shape} and {b.shape}")
    hi = np.maximum(a, b)  # propagates NaN (np.fmax would not)
    lo = np.minimum(a, b)
    ok = (hi <= 0.0) & (lo < 0.0) & np.isfinite(hi) & np.isfinite(lo)
    with np.errstate(invalid="ignore", divide="ignore"):
        si = np.where(ok, 2.0 * (lo - hi) / (lo + hi), np.nan)
    return si + 0.0  # a sphere gives -0.0; report +0.0


def _edges(faces, n_vertices):
    faces = validate.faces3(faces, n_vertices)
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    return i, j


def find_candidates(
    verts,
    faces,
    H,
    k1,
    k2,
    *,
    h_window_cm=(-8.0, -1.0),
    si_max=1.2,
    min_vertices=1,
    min_area_mm2=0.0,
    nan_si="cylinder",
    exclude=None,
    areas=None,
) -> CandidateTable:
    """Polyp candidates: clusters of mesh vertices with polyp-like curvature (paper §3.1).

    Parameters
    ----------
    verts : (V, 3) array_like of float
        Vertex positions in mm, (z, y, x).
    faces : (F, 3) array_like of int
        Triangles as vertex indices; they define the connectivity used for clustering.
    H, k1, k2 : (V,) array_like of float
        Mean and principal curvatures in mm⁻¹, lumen convention (polyp: H < 0,
        k2 ≤ k1 < 0). NaN where the estimator failed.
    h_window_cm : (2,) float, keyword-only
        Mean-curvature window in cm⁻¹, inclusive, bounds in either order (the paper writes
        "−1 ≤ H ≤ −8"). Default (−8, −1) cm⁻¹: −0.8 ≤ H ≤ −0.1 mm⁻¹ (sphere radii 1.25–10 mm).
    si_max : float, keyword-only
        Keep clusters whose mean sphericity index is ≤ ``si_max`` (paper: 1.2).
    min_vertices : int, keyword-only
        Keep clusters with at least this many vertices. The default 1 keeps them all so that
        the paper's N sweep can be done afterwards with :func:`select_min_vertices`.
    min_area_mm2 : float, keyword-only
        Keep clusters of at least this surface area (default 0: all); the area sweep is
        :func:`select_min_area`.
    nan_si : {"cylinder", "exclude"}, keyword-only
        What a vertex in the H window with undefined SI (k1 > 0: a saddle, typical of a
        fold/wall junction) adds to its cluster's mean SI. ``"cylinder"`` (default): SI = 2,
        the least spherical value (Eq. 15 would give > 2: the closest bounded reading, and it
        keeps saddle-rich folds from passing on a few elliptic vertices). ``"exclude"``: left
        out of the mean (a cluster with no defined SI has mean SI NaN and is dropped).
    exclude : (V,) array_like of bool, optional, keyword-only
        Vertices that never enter a cluster (e.g. :func:`near_boundary`).
    areas : (V,) array_like of float, optional, keyword-only
        :func:`vertex_areas` of this mesh, when the caller has it already (several rules or
        estimators on one mesh); computed here otherwise.

    Returns
    -------
    table : CandidateTable
        One row per kept candidate, sorted by (z, y, x): centroid ``z, y, x`` (unweighted
        vertex mean, mm), ``n_vertices``, ``mean_H`` (mm⁻¹), ``mean_SI`` (see ``nan_si``),
        ``n_si_defined``, ``area_mm2`` (sum of :func:`vertex_areas`),
        ``equivalent_diameter_mm`` and per vertex ``labels`` (row, −1 if none). A vertex
        passes the H test only if H, k1 and k2 are all finite, so NaN curvature never enters
        a cluster; clusters are connected over mesh edges whose both ends pass.
    """
    verts = validate.points3(verts, name="verts")
    nv = verts.shape[0]
    H, k1, k2 = (validate.per_vertex(a, nv, name=n) for n, a in (("H", H), ("k1", k1), ("k2", k2)))
    h_lo, h_hi = _check_filter(h_window_cm, si_max, min_vertices, min_area_mm2, nan_si)
    i, j = _edges(faces, nv)
    if areas is not None:
        areas = validate.per_vertex(areas, nv, name="areas", nonnegative=True)
    passing = _passing(H, k1, k2, h_lo, h_hi, exclude)
    idx = np.flatnonzero(passing)
    if idx.size == 0:
        return CandidateTable.empty(nv)
    n_comp, comp = _components(passing, idx, i, j)
    areas = vertex_areas(verts, faces) if areas is None else areas
    stats = _cluster_stats(verts, H[idx], k1[idx], k2[idx], idx, comp, n_comp, areas[idx], nan_si=nan_si)
    ok = (
        (stats["mean_SI"] <= si_max)  # NaN SI fails
        & (stats["n_vertices"] >= min_vertices)
        & (stats["area_mm2"] >= min_area_mm2)
    )
    kept = np.flatnonzero(ok)
    if kept.size == 0:
        return CandidateTable.empty(nv)
    order = kept[np.lexsort((stats["x"][kept], stats["y"][kept], stats["z"][kept]))]
    row_of_comp = np.full(n_comp, -1, dtype=np.int64)
    row_of_comp[order] = np.arange(order.size)
    labels = np.full(nv, -1, dtype=np.int64)
    labels[idx] = row_of_comp[comp]
    return CandidateTable(**{c: stats[c][order] for c in CANDIDATE_COLUMNS}, labels=labels)


def find_cap_candidates(
    verts,
    faces,
    H,
    k1,
    k2,
    *,
    h_window_cm=CAP_RULE["h_window_cm"],
    si_vertex_max=CAP_RULE["si_vertex_max"],
    min_area_mm2=CAP_RULE["min_area_mm2"],
    exclude=None,
    areas=None,
) -> CandidateTable:
    """The cap rule: clusters of cap-shaped vertices, flat lesions and polyps on folds included.

    A vertex passes when H lies in ``h_window_cm`` and its own sphericity index (Eq. 15) is at
    most ``si_vertex_max``; passing vertices are clustered over mesh edges as in
    :func:`find_candidates`, and clusters of at least ``min_area_mm2`` are kept. Because the
    shape test is made per vertex, ridge vertices (a fold's crest, SI ≈ 2) never join a cap's
    cluster, and the lower H bound reaches the gentle domes of flat lesions.

    Parameters
    ----------
    verts : (V, 3) array_like of float
        Vertex positions in mm, (z, y, x).
    faces : (F, 3) array_like of int
        Triangles as vertex indices.
    H, k1, k2 : (V,) array_like of float
        Mean and principal curvatures in mm⁻¹, lumen convention; NaN where not estimated.
    h_window_cm : (2,) float, keyword-only
        Mean-curvature window in cm⁻¹ (default −8 … −0.3).
    si_vertex_max : float, keyword-only
        Largest sphericity index of a passing vertex (default 1).
    min_area_mm2 : float, keyword-only
        Smallest cluster area kept (default 10 mm²).
    exclude : (V,) array_like of bool, optional, keyword-only
        Vertices that never enter a cluster.
    areas : (V,) array_like of float, optional, keyword-only
        :func:`vertex_areas` of this mesh, if already made (as :func:`find_candidates`).

    Returns
    -------
    table : CandidateTable
        As :func:`find_candidates` (``mean_SI`` is the mean over the cluster's vertices, all of
        them defined and ≤ ``si_vertex_max``).

    Examples
    --------
    A flat dome the paper's window misses (H = −0.05 mm⁻¹ on every vertex of a grid):

    >>> import numpy as np
    >>> yy, xx = np.mgrid[0:8, 0:8].reshape(2, -1).astype(float)
    >>> verts = np.c_[np.zeros(64), yy, xx]
    >>> q = np.arange(64).reshape(8, 8)[:-1, :-1].ravel()
    >>> faces = np.r_[np.c_[q, q + 1, q + 8], np.c_[q + 1, q + 9, q + 8]]
    >>> H, k = np.full(64, -0.05), np.full(64, -0.05)
    >>> find_candidates(verts, faces, H, k, k).n_vertices.size, find_cap_candidates(verts, faces, H, k, k).n_vertices.size
    (0, 1)
    """
    if not (np.isfinite(si_vertex_max) and 0.0 <= si_vertex_max <= 2.0):
        raise ValueError(f"si_vertex_max must be in [0, 2], got {si_vertex_max}")
    verts = validate.points3(verts, name="verts")
    nv = verts.shape[0]
    k1, k2 = (validate.per_vertex(a, nv, name=n) for n, a in (("k1", k1), ("k2", k2)))
    with np.errstate(invalid="ignore"):
        cap_like = sphericity_index(k1, k2) <= si_vertex_max  # NaN (saddle, flat) fails
    off = ~cap_like
    if exclude is not None:
        exclude = np.asarray(exclude)
        if exclude.shape != (nv,):
            raise ValueError(f"exclude must have shape {(nv,)} to match verts, got {exclude.shape}")
        off |= exclude.astype(bool)
    return find_candidates(
        verts,
        faces,
        H,
        k1,
        k2,
        h_window_cm=h_window_cm,
        si_max=si_vertex_max,
        min_area_mm2=min_area_mm2,
        exclude=off,
        areas=areas,
    )


def is_paper_rule(row) -> bool:
    """Whether a candidates.csv row comes from the paper's filter (rule ``paper``; a results
    folder from before the ``rule`` column has only those)."""
    return str(row.get("rule") or "paper") == "paper"


def _passing(H, k1, k2, h_lo, h_hi, exclude):
    """(V,) bool: finite curvature with H in the window, not excluded."""
    passing = np.isfinite(H) & np.isfinite(k1) & np.isfinite(k2) & (H >= h_lo) & (H <= h_hi)
    if exclude is not None:
        exclude = np.asarray(exclude)
        if exclude.shape != H.shape:
            raise ValueError(f"exclude must have shape {H.shape} to match verts, got {exclude.shape}")
        passing &= ~exclude.astype(bool)
    return passing


def _check_filter(h_window_cm, si_max, min_vertices, min_area_mm2, nan_si):
    """The filter's parameters checked; returns the H window in mm⁻¹ (low, high)."""
    h_window_cm = np.asarray(h_window_cm, dtype=np.float64)
    if h_window_cm.shape != (2,) or not np.all(np.isfinite(h_window_cm)):
        raise ValueError(f"h_window_cm must be two finite numbers, got {h_window_cm.tolist()}")
    if not np.isfinite(si_max):
        raise ValueError(f"si_max must be finite, got {si_max}")
    if int(min_vertices) != min_vertices or min_vertices < 1:
        raise ValueError(f"min_vertices must be a positive integer, got {min_vertices}")
    if nan_si not in _NAN_SI_RULES:
        raise ValueError(f"nan_si must be one of {_NAN_SI_RULES}, got {nan_si!r}")
    if not (np.isfinite(min_area_mm2) and min_area_mm2 >= 0):
        raise ValueError(f"min_area_mm2 must be a non-negative number, got {min_area_mm2}")
    h_lo, h_hi = np.sort(h_window_cm) / 10.0  # cm⁻¹ -> mm⁻¹
    return h_lo, h_hi


def _components(passing, idx, i, j):
    """Connected components of the subgraph induced by the passing vertices (``idx``): an
    edge (i, j) counts only if both its ends pass. Returns (count, component of each idx)."""
    local = np.full(passing.shape[0], -1, dtype=np.int64)
    local[idx] = np.arange(idx.size)
    keep = passing[i] & passing[j]
    graph = sparse.coo_matrix(
        (np.ones(int(keep.sum()), dtype=np.int8), (local[i[keep]], local[j[keep]])),
        shape=(idx.size, idx.size),
    ).tocsr()
    return csgraph.connected_components(graph, directed=False)


def _cluster_stats(verts, H, k1, k2, idx, comp, n_comp, areas, *, nan_si):
    """Per-component columns (unsorted) of the passing vertices ``idx`` (H, k1, k2, areas at
    idx)."""
    si = sphericity_index(k1, k2)
    defined = np.isfinite(si)
    if nan_si == "cylinder":
        si_used = np.where(defined, si, 2.0)
        w = np.ones(idx.size)
    else:
        si_used = np.where(defined, si, 0.0)
        w = defined.astype(np.float64)
    count = np.bincount(comp, minlength=n_comp)
    centroid = [np.bincount(comp, weights=verts[idx, a], minlength=n_comp) / count for a in range(3)]
    w_sum = np.bincount(comp, weights=w, minlength=n_comp)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_si = np.bincount(comp, weights=si_used * w, minlength=n_comp) / w_sum
    area = np.bincount(comp, weights=areas, minlength=n_comp)
    return {
        "z": centroid[0],
        "y": centroid[1],
        "x": centroid[2],
        "n_vertices": count.astype(np.int64),
        "mean_H": np.bincount(comp, weights=H, minlength=n_comp) / count,
        "mean_SI": mean_si,
        "n_si_defined": np.bincount(comp, weights=defined, minlength=n_comp).astype(np.int64),
        "area_mm2": area,
        "equivalent_diameter_mm": equivalent_diameter(area),
    }


def select_min_vertices(table, min_vertices):
    """Rows of a candidate table with at least ``min_vertices`` vertices (the paper's N).

    Parameters
    ----------
    table : CandidateTable or dict of ndarray
        As returned by :func:`find_candidates` (then a CandidateTable is returned); per-row
        columns have length C. Extra per-row columns of a dict (same length C, e.g.
        ``polyp_id``) are filtered too.
    min_vertices : int
        The threshold N; a cluster with exactly N vertices is kept.

    Returns
    -------
    table : dict of ndarray
        The kept rows in the same order. If ``labels`` (V,) is present it is renumbered to
        the new rows (−1 for vertices of dropped clusters).
    """
    if "n_vertices" not in table:
        raise ValueError("table has no 'n_vertices' column")
    if int(min_vertices) != min_vertices or min_vertices < 1:
        raise ValueError(f"min_vertices must be a positive integer, got {min_vertices}")
    return _select_rows(table, np.asarray(table["n_vertices"]) >= min_vertices)


def select_min_area(table, min_area_mm2):
    """Rows of a candidate table whose cluster area is at least ``min_area_mm2`` (mm²).

    As :func:`select_min_vertices`, on the ``area_mm2`` column: the size threshold in mm²,
    which means the same polyp size at every resolution (``docs/workflow.md`` gives the area
    that the paper's N = 9–16 corresponds to at the paper's resolution).
    """
    if "area_mm2" not in table:
        raise ValueError("table has no 'area_mm2' column")
    if not (np.isfinite(min_area_mm2) and min_area_mm2 >= 0):
        raise ValueError(f"min_area_mm2 must be a non-negative number, got {min_area_mm2}")
    return _select_rows(table, np.asarray(table["area_mm2"], dtype=np.float64) >= min_area_mm2)


def _select_rows(table, keep):
    if isinstance(table, CandidateTable):
        return table.select(keep)
    n = keep.shape[0]
    out = {}
    for key, col in table.items():
        if key == "labels":
            continue
        col = np.asarray(col)
        if col.shape[:1] != (n,):
            raise ValueError(f"column {key!r} has {col.shape[:1]} rows, expected {(n,)}")
        out[key] = col[keep]
    if "labels" in table:
        labels = np.asarray(table["labels"], dtype=np.int64)
        new_row = np.full(n + 1, -1, dtype=np.int64)  # slot -1 maps "no candidate"
        new_row[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
        out["labels"] = np.where(labels >= 0, new_row[labels], -1)
    return out


def vertex_areas(verts, faces) -> np.ndarray:
    """Area of each vertex: one third of the area of every triangle around it (mm²).

    Parameters
    ----------
    verts : (V, 3) array_like of float, mm
    faces : (F, 3) array_like of int

    Returns
    -------
    area : (V,) float64; ``area.sum()`` is the mesh's surface area.
    """
    verts = np.asarray(verts, dtype=np.float64)
    _edges(faces, len(verts))  # validates faces
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    tri = _triangle_areas(verts, f)
    return np.bincount(f.ravel(), weights=np.repeat(tri / 3.0, 3), minlength=len(verts))


def surface_area(verts, faces) -> float:
    """The mesh's surface area (mm²): the sum of its triangles' areas, as ``vertex_areas(verts,
    faces).sum()`` up to rounding, without the per-vertex sums (a quarter of the time).

    >>> verts = np.array([[0.0, 0, 0], [0, 2, 0], [0, 0, 3]])
    >>> surface_area(verts, [[0, 1, 2]])
    3.0
    """
    verts = validate.points3(verts)
    f = validate.faces3(faces, len(verts))
    return float(_triangle_areas(verts, f).sum())


def _triangle_areas(verts: np.ndarray, f: np.ndarray) -> np.ndarray:
    out = np.empty(len(f))
    _triangle_areas_kernel(np.ascontiguousarray(verts), np.ascontiguousarray(f), out)
    return out


@njit(cache=True, nogil=True)
def _triangle_areas_kernel(verts, f, out):
    # half the cross product's length, face by face (the vectorised gathers and temporaries
    # were eight times slower on a paper-scale mesh)
    for i in range(f.shape[0]):
        p, q, r = f[i, 0], f[i, 1], f[i, 2]
        a0, a1, a2 = verts[q, 0] - verts[p, 0], verts[q, 1] - verts[p, 1], verts[q, 2] - verts[p, 2]
        b0, b1, b2 = verts[r, 0] - verts[p, 0], verts[r, 1] - verts[p, 1], verts[r, 2] - verts[p, 2]
        c0 = a1 * b2 - a2 * b1
        c1 = a2 * b0 - a0 * b2
        c2 = a0 * b1 - a1 * b0
        out[i] = 0.5 * np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)


def equivalent_diameter(area_mm2):
    """Diameter (mm) of the hemisphere whose curved surface has the given area: sqrt(2 A / π).

    A hemispherical polyp cap of diameter D has area π D² / 2, so a cluster covering it gives D
    (a flat disc of the same area would have diameter sqrt(4 A / π), √2 times larger).
    """
    return np.sqrt(2.0 * np.asarray(area_mm2, dtype=np.float64) / np.pi)


# shortest open boundary taken as a cut (volume end, field of view): a cut colon is 75 mm or
# more around; marching cubes leaves holes of a few mm where the lumen meets cleansed content
MIN_BOUNDARY_LOOP_MM = 20.0


def boundary_vertices(faces, n_vertices: int, *, verts=None, min_loop_mm: float = 0.0) -> np.ndarray:
    """Vertices on an open boundary of the mesh: ends of edges that belong to one face only.

    Parameters
    ----------
    faces : (F, 3) array_like of int
    n_vertices : int
    verts : (V, 3) array_like of float, mm, optional, keyword-only
        Needed with ``min_loop_mm``.
    min_loop_mm : float, keyword-only
        Keep only boundaries (connected sets of boundary edges) at least this long in total.
        A volume end or a field-of-view cut leaves a long boundary (a cut colon is 75 mm or
        more around); a tiny hole of a few faces that marching cubes leaves where the lumen
        meets cleansed content is a few mm long and says nothing about a cut.

    Returns
    -------
    mask : (n_vertices,) bool
    """
    i, j = _edges(faces, n_vertices)
    if i.size == 0:
        return np.zeros(n_vertices, dtype=bool)
    key = np.minimum(i, j) * np.int64(n_vertices) + np.maximum(i, j)
    uniq, count = np.unique(key, return_counts=True)
    once = uniq[count == 1]
    a, b = once // n_vertices, once % n_vertices
    mask = np.zeros(n_vertices, dtype=bool)
    if min_loop_mm > 0 and len(once):
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        if verts is None:
            raise ValueError("boundary_vertices: verts are needed with min_loop_mm")
        v = np.asarray(verts, dtype=np.float64)
        graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n_vertices, n_vertices))
        _, comp = connected_components(graph, directed=False)
        length = np.bincount(comp[a], weights=np.linalg.norm(v[a] - v[b], axis=1), minlength=comp.max() + 1)
        keep = length[comp[a]] >= min_loop_mm
        a, b = a[keep], b[keep]
    mask[a] = True
    mask[b] = True
    return mask


def near_boundary(verts, faces, *, radius_mm: float, min_loop_mm: float = MIN_BOUNDARY_LOOP_MM) -> np.ndarray:
    """Vertices within ``radius_mm`` (Euclidean) of an open mesh boundary.

    Where the volume or the field of view ends, the colon wall mesh is cut open; patch fits and
    the kernel filter there see only one side, and a cut tube end looks like a polyp. Euclidean
    distance never exceeds the distance along the surface, so every vertex whose neighbourhood
    of radius ``radius_mm`` reaches the boundary is marked.

    Parameters
    ----------
    verts : (V, 3) array_like of float, mm
    faces : (F, 3) array_like of int
    radius_mm : float
        Distance to mark (the largest patch radius).
    min_loop_mm : float, keyword-only
        Boundaries shorter than this in total are small holes, not cuts, and are ignored
        (:func:`boundary_vertices`).

    Returns
    -------
    mask : (V,) bool; all False on a closed mesh.
    """
    from scipy.spatial import cKDTree

    verts = validate.points3(verts, name="verts")
    if not (np.isfinite(radius_mm) and radius_mm >= 0):
        raise ValueError(f"radius_mm must be a non-negative number, got {radius_mm}")
    edge = boundary_vertices(faces, len(verts), verts=verts, min_loop_mm=min_loop_mm)
    if not edge.any():
        return edge
    d, _ = cKDTree(verts[edge]).query(verts, k=1, distance_upper_bound=radius_mm * (1 + 1e-9) + 1e-9)
    return edge | (d <= radius_mm)


def candidates_to_rows(table, **constant):
    """A candidate table as a list of plain-Python row dicts (for a CSV writer).

    Parameters
    ----------
    table : dict of ndarray
        Per-row columns of length C (``labels``, being per vertex, is left out).
    **constant
        Columns with the same value on every row, put first (e.g. ``method="kernel"``).

    Returns
    -------
    rows : list of dict
        C dicts with plain ``int``/``float``/``str`` values.
    """
    cols = [k for k in table if k != "labels"]
    n = len(np.asarray(table[cols[0]])) if cols else 0
    rows = []
    for r in range(n):
        row = dict(constant)
        for k in cols:
            v = np.asarray(table[k])[r]
            row[k] = v.item() if isinstance(v, np.generic) else v
        rows.append(row)
    return rows


def candidate_rows(
    table,
    *,
    dataset_id: str,
    method: str,
    spacing,
    origin,
    lps_affine=None,
    polyp_id=None,
    fp_source=None,
    rule: str = "paper",
) -> list[dict]:
    """Rows of candidates.csv for one estimator and rule of one dataset (columns :data:`ROW_COLUMNS`).

    Parameters
    ----------
    table : CandidateTable
        From :func:`find_candidates` (rows in its deterministic (z, y, x) order); any mapping
        with its columns will do.
    dataset_id, method : str
        ``candidate_id`` is ``f"{dataset_id}-{method}-{k:03d}"``, k the row of ``table``
        (the value in its ``labels``); ``f"{dataset_id}-{method}-cap-{k:03d}"`` for the cap rule.
    spacing, origin : (3,) float
        Of the volume, (z, y, x) mm: the centroid's voxel index (``voxel_z``, ``voxel_y``,
        ``voxel_x``) is the nearest voxel, ``floor((p - origin) / spacing + 0.5)``.
    lps_affine : (4, 4) array_like, optional
        Maps the homogeneous voxel index (k, j, i, 1), in (z, y, x) order, to DICOM patient
        coordinates (x, y, z, 1) in mm (LPS); applied to the centroid's fractional index. Without
        it (synthetic or .npy stores) LPS is taken as the volume frame itself:
        lps_x = x, lps_y = y, lps_z = z.
    polyp_id, fp_source : sequence of str, optional
        Per row ('' if not given).
    rule : {"paper", "cap"}, keyword-only
        The rule that found the candidates (:data:`RULES`).

    Returns
    -------
    rows : list of dict with plain int/float/str values.
    """
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    n = len(np.asarray(table["n_vertices"]))
    zyx = np.stack([np.asarray(table[c], dtype=np.float64) for c in "zyx"], axis=1).reshape(n, 3)
    voxel, lps = _voxel_and_lps(zyx, spacing=spacing, origin=origin, lps_affine=lps_affine)
    polyp_id = [""] * n if polyp_id is None else list(polyp_id)
    fp_source = [""] * n if fp_source is None else list(fp_source)
    if len(polyp_id) != n or len(fp_source) != n:
        raise ValueError(f"polyp_id and fp_source must have {n} entries")
    f64 = {
        c: np.asarray(table[c], dtype=np.float64)
        for c in ("mean_H", "mean_SI", "area_mm2", "equivalent_diameter_mm")
    }
    columns = {
        "candidate_id": [
            f"{dataset_id}-{method}-{'' if rule == 'paper' else rule + '-'}{k:03d}" for k in range(n)
        ],
        "method": [method] * n,
        "rule": [rule] * n,
        **{c: zyx[:, a].tolist() for a, c in enumerate("zyx")},
        "n_vertices": np.asarray(table["n_vertices"]).astype(np.int64).tolist(),
        **{c: v.tolist() for c, v in f64.items()},
        "polyp_id": [str(p or "") for p in polyp_id],
        "fp_source": [str(p or "") for p in fp_source],
        **{f"voxel_{c}": voxel[:, a].tolist() for a, c in enumerate("zyx")},
        **{f"lps_{c}": lps[:, a].tolist() for a, c in enumerate("xyz")},
    }
    # ROW_COLUMNS is the one list of these columns and their order (storage's candidates.csv
    # schema starts with it: tests/test_results_schema.py)
    return [{c: columns[c][k] for c in ROW_COLUMNS} for k in range(n)]


def _voxel_and_lps(zyx, *, spacing, origin, lps_affine):
    """(C, 3) nearest voxel index and (C, 3) LPS position (x, y, z) of centroids in the volume frame."""
    spacing = np.asarray(validate.spacing3(spacing))
    origin = np.asarray(validate.origin3(origin))
    frac = (zyx - origin) / spacing
    voxel = np.floor(frac + 0.5).astype(np.int64)
    if lps_affine is None:
        return voxel, zyx[:, ::-1]
    A = np.asarray(lps_affine, dtype=np.float64)
    if A.shape == (16,):
        A = A.reshape(4, 4)
    if A.shape != (4, 4) or not np.all(np.isfinite(A)):
        raise ValueError(f"lps_affine must be a finite 4x4 matrix, got shape {A.shape}")
    return voxel, (np.c_[frac, np.ones(len(zyx))] @ A.T)[:, :3]


def detected_rows(rows, *, min_vertices: int = DETECTION_MIN_VERTICES) -> list[dict]:
    """The candidates.csv rows that count as detected: the one place that decides it.

    Parameters
    ----------
    rows : sequence of dict
        candidates.csv rows (as written, or read back as strings).
    min_vertices : int, keyword-only
        The paper's cluster-size threshold N (default :data:`DETECTION_MIN_VERTICES`).

    Returns
    -------
    rows : list of dict
        A row whose ``detected`` column is set (a classifier's verdict: true/false, 1/0) is kept
        if it says so; otherwise a row of the paper's filter is kept if
        ``n_vertices >= min_vertices`` (a cap-rule row only ever by a classifier's verdict).
    """
    if int(min_vertices) != min_vertices or min_vertices < 1:
        raise ValueError(f"min_vertices must be a positive integer, got {min_vertices}")
    out = []
    for r in rows:
        verdict = classifier_verdict(r)
        if verdict is None:
            keep = is_paper_rule(r) and int(float(r["n_vertices"])) >= min_vertices
        else:
            keep = verdict
        if keep:
            out.append(dict(r))
    return out


def classifier_verdict(row) -> bool | None:
    """A candidates.csv row's ``detected`` column as a bool (true/false, 1/0, yes/no, as
    written or read back as a string), or None where no classifier decided (absent or empty)."""
    verdict = row.get("detected")
    if verdict in (None, ""):
        return None
    return str(verdict).strip().lower() in ("1", "true", "yes")
