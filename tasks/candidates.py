"""Polyp candidates from per-vertex surface curvature (Huang, Summers & Hara 2005, §3.1).

The paper's shape filter, in its order:

1. keep vertices whose mean curvature lies in a window (−8 ≤ H ≤ −1 cm⁻¹);
2. cluster the kept vertices over mesh connectivity;
3. keep clusters whose mean sphericity index (Eq. 15) is at most 1.2;
4. drop clusters with fewer than N vertices (the paper sweeps N = 9..16, Fig. 8).

Curvature is in mm⁻¹ and in the lumen convention (``docs/internal-api.md``): a polyp bulging
into the air has H < 0 and k2 ≤ k1 < 0. The window is given in cm⁻¹, as in the paper, and
divided by 10 here.

``find_candidates`` keeps every cluster that passes steps 1–3 together with its vertex count
(``min_vertices=1`` by default), so the N sweep is a row filter (:func:`select_min_vertices`)
and needs no recomputation.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

__all__ = [
    "sphericity_index",
    "find_candidates",
    "select_min_vertices",
    "candidates_to_rows",
    "CANDIDATE_COLUMNS",
]

# Per-candidate columns of the table returned by find_candidates (``labels`` is per vertex).
CANDIDATE_COLUMNS = ("z", "y", "x", "n_vertices", "mean_H", "mean_SI", "n_si_defined")

_NAN_SI_RULES = ("cylinder", "exclude")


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
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if faces.size and not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {faces.dtype}")
    faces = faces.astype(np.int64, copy=False)
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise ValueError(f"faces index vertices outside 0..{n_vertices - 1}")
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
    nan_si="cylinder",
):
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
        Mean-curvature window in cm⁻¹, inclusive at both ends; the order of the two bounds
        does not matter (the paper writes "−1 ≤ H ≤ −8"). Default (−8, −1) cm⁻¹, i.e.
        −0.8 ≤ H ≤ −0.1 mm⁻¹ (sphere radii 1.25–10 mm).
    si_max : float, keyword-only
        Keep clusters whose mean sphericity index is ≤ ``si_max`` (paper: 1.2).
    min_vertices : int, keyword-only
        Keep clusters with at least this many vertices. The default 1 keeps them all so that
        the paper's N sweep can be done afterwards with :func:`select_min_vertices`.
    nan_si : {"cylinder", "exclude"}, keyword-only
        What a vertex in the H window whose SI is undefined (k1 > 0: a saddle, typical of a
        fold/wall junction) contributes to its cluster's mean SI. ``"cylinder"`` (default)
        counts it as SI = 2, the least spherical value the index takes; the raw Eq. 15 would
        give it SI > 2, so this is the closest bounded reading of the paper and it keeps
        saddle-rich fold clusters from passing on a few elliptic vertices. ``"exclude"``
        leaves it out of the mean (a cluster with no defined SI then has mean SI NaN and is
        dropped).

    Returns
    -------
    table : dict of ndarray
        One row per kept candidate, sorted by (z, y, x):

        - ``z``, ``y``, ``x`` : (C,) float64, centroid (unweighted vertex mean) in mm;
        - ``n_vertices`` : (C,) int64, cluster size;
        - ``mean_H`` : (C,) float64, mean of H over the cluster in mm⁻¹;
        - ``mean_SI`` : (C,) float64, mean sphericity index (see ``nan_si``);
        - ``n_si_defined`` : (C,) int64, vertices of the cluster with a defined SI;
        - ``labels`` : (V,) int64, row of the candidate each vertex belongs to, −1 if none.

    Notes
    -----
    A vertex passes the H test only if H, k1 and k2 are all finite, so NaN curvature never
    enters a cluster. Clusters are the connected components of the subgraph of the mesh
    induced by the passing vertices (an edge counts only if both its ends pass).

    References
    ----------
    .. [1] A. Huang, R. M. Summers, A. K. Hara, Proc. SPIE 5746 (2005), §3.1.
    """
    verts = np.asarray(verts, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {verts.shape}")
    nv = verts.shape[0]
    arrays = []
    for name, a in (("H", H), ("k1", k1), ("k2", k2)):
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (nv,):
            raise ValueError(f"{name} must have shape ({nv},) to match verts, got {a.shape}")
        arrays.append(a)
    H, k1, k2 = arrays
    h_window_cm = np.asarray(h_window_cm, dtype=np.float64)
    if h_window_cm.shape != (2,) or not np.all(np.isfinite(h_window_cm)):
        raise ValueError(f"h_window_cm must be two finite numbers, got {h_window_cm.tolist()}")
    if not np.isfinite(si_max):
        raise ValueError(f"si_max must be finite, got {si_max}")
    if int(min_vertices) != min_vertices or min_vertices < 1:
        raise ValueError(f"min_vertices must be a positive integer, got {min_vertices}")
    if nan_si not in _NAN_SI_RULES:
        raise ValueError(f"nan_si must be one of {_NAN_SI_RULES}, got {nan_si!r}")
    i, j = _edges(faces, nv)

    h_lo, h_hi = np.sort(h_window_cm) / 10.0  # cm⁻¹ -> mm⁻¹
    finite = np.isfinite(H) & np.isfinite(k1) & np.isfinite(k2)
    passing = finite & (H >= h_lo) & (H <= h_hi)

    idx = np.flatnonzero(passing)
    labels = np.full(nv, -1, dtype=np.int64)
    empty = _empty_table(labels)
    if idx.size == 0:
        return empty

    # Connected components of the induced subgraph, on the passing vertices only.
    local = np.full(nv, -1, dtype=np.int64)
    local[idx] = np.arange(idx.size)
    keep = passing[i] & passing[j]
    graph = sparse.coo_matrix(
        (np.ones(int(keep.sum()), dtype=np.int8), (local[i[keep]], local[j[keep]])),
        shape=(idx.size, idx.size),
    ).tocsr()
    n_comp, comp = csgraph.connected_components(graph, directed=False)

    si = sphericity_index(k1[idx], k2[idx])
    defined = np.isfinite(si)
    if nan_si == "cylinder":
        si_used = np.where(defined, si, 2.0)
        w = np.ones(idx.size)
    else:
        si_used = np.where(defined, si, 0.0)
        w = defined.astype(np.float64)

    count = np.bincount(comp, minlength=n_comp)
    n_def = np.bincount(comp, weights=defined, minlength=n_comp).astype(np.int64)
    centroid = np.stack(
        [np.bincount(comp, weights=verts[idx, a], minlength=n_comp) / count for a in range(3)],
        axis=1,
    )
    mean_H = np.bincount(comp, weights=H[idx], minlength=n_comp) / count
    w_sum = np.bincount(comp, weights=w, minlength=n_comp)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_si = np.bincount(comp, weights=si_used * w, minlength=n_comp) / w_sum

    ok = (mean_si <= si_max) & (count >= min_vertices)  # NaN mean SI fails here
    kept = np.flatnonzero(ok)
    if kept.size == 0:
        return empty
    order = kept[np.lexsort((centroid[kept, 2], centroid[kept, 1], centroid[kept, 0]))]

    row_of_comp = np.full(n_comp, -1, dtype=np.int64)
    row_of_comp[order] = np.arange(order.size)
    labels[idx] = row_of_comp[comp]
    return {
        "z": centroid[order, 0].copy(),
        "y": centroid[order, 1].copy(),
        "x": centroid[order, 2].copy(),
        "n_vertices": count[order].astype(np.int64),
        "mean_H": mean_H[order],
        "mean_SI": mean_si[order],
        "n_si_defined": n_def[order],
        "labels": labels,
    }


def _empty_table(labels):
    table = {c: np.empty(0, dtype=np.float64) for c in CANDIDATE_COLUMNS}
    table["n_vertices"] = np.empty(0, dtype=np.int64)
    table["n_si_defined"] = np.empty(0, dtype=np.int64)
    table["labels"] = labels
    return table


def select_min_vertices(table, min_vertices):
    """Rows of a candidate table with at least ``min_vertices`` vertices (the paper's N).

    Parameters
    ----------
    table : dict of ndarray
        As returned by :func:`find_candidates`; per-row columns have length C. Extra per-row
        columns (same length C, e.g. ``polyp_id``) are filtered too.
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
    n = np.asarray(table["n_vertices"])
    if int(min_vertices) != min_vertices or min_vertices < 1:
        raise ValueError(f"min_vertices must be a positive integer, got {min_vertices}")
    keep = n >= min_vertices
    out = {}
    for key, col in table.items():
        if key == "labels":
            continue
        col = np.asarray(col)
        if col.shape[:1] != n.shape:
            raise ValueError(f"column {key!r} has {col.shape[:1]} rows, expected {n.shape}")
        out[key] = col[keep]
    if "labels" in table:
        labels = np.asarray(table["labels"], dtype=np.int64)
        new_row = np.full(n.size + 1, -1, dtype=np.int64)  # slot -1 maps "no candidate"
        new_row[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
        out["labels"] = np.where(labels >= 0, new_row[labels], -1)
    return out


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
