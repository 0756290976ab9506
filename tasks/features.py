"""Per-candidate features for a classifier: shape, CT attenuation and position (issue 11).

A candidate is a cluster of mesh vertices (``labels`` of :func:`tasks.candidates.find_candidates`:
the candidate row of each vertex, −1 for none). Every feature is a (C,) float64 array, one value
per candidate row; NaN where a feature is undefined (no surrounding wall found, no gravity
direction, no air–fluid level). Units are in :data:`FEATURES`.

Conventions (``docs/internal-api.md``): positions in mm, (z, y, x) volume frame; unit normals
point into the lumen (air); curvature in mm⁻¹, lumen convention (a polyp cap has k2 ≤ k1 < 0).

Shape
    Mean and SD over the cluster of H, K, the shape index and the curvedness; the area; the
    height of the cluster above the surrounding wall along the cluster's mean normal; the
    elongation of the cluster in its tangent plane (PCA of its vertices).
Attenuation
    The raw CT volume sampled (trilinear) along the inward normal (−n, into the tissue) of
    every cluster vertex at :data:`DEPTHS_MM` below the surface: mean and SD HU, the fraction
    of samples that are air (< :data:`AIR_HU`: air inclusions, typical of stool), the fraction
    tagged (> :data:`TAGGED_HU`: tagged stool or fluid), and a texture measure (the mean
    absolute HU change between successive samples along a ray, HU mm⁻¹).
Position
    The cosine between the cluster's mean normal and gravity (−1: the candidate faces up from
    the dependent wall, where stool and fluid collect), a dependent-wall flag, and the distance
    to the nearest air–fluid level (:func:`air_fluid_levels`).
"""

from __future__ import annotations

import warnings

import numpy as np
from numba import njit
from scipy import ndimage
from scipy.spatial import cKDTree

from .candidates import vertex_areas
from .validate import per_vertex

__all__ = [
    "FEATURES",
    "FEATURE_NAMES",
    "DEPTHS_MM",
    "AIR_HU",
    "TAGGED_HU",
    "shape_index",
    "curvedness",
    "gravity_direction",
    "air_fluid_levels",
    "candidate_features",
]

# name -> units (the column order of candidates.csv and of a model's feature vector)
FEATURES = {
    "n_vertices": "1",
    "area_mm2": "mm^2",
    "mean_H": "mm^-1",
    "sd_H": "mm^-1",
    "mean_K": "mm^-2",
    "sd_K": "mm^-2",
    "mean_shape_index": "1",
    "sd_shape_index": "1",
    "mean_curvedness": "mm^-1",
    "sd_curvedness": "mm^-1",
    "height_mm": "mm",
    "elongation": "1",
    "hu_mean": "HU",
    "hu_sd": "HU",
    "air_fraction": "1",
    "tagged_fraction": "1",
    "texture_hu_per_mm": "HU mm^-1",
    "normal_gravity_cos": "1",
    "dependent": "1",
    "fluid_distance_mm": "mm",
}
FEATURE_NAMES = tuple(FEATURES)

DEPTHS_MM = (1.0, 1.5, 2.0, 2.5, 3.0)  # below the surface, along the inward normal
AIR_HU = -400.0  # a sample below this is air (an air inclusion when inside the candidate)
TAGGED_HU = 200.0  # a sample above this is tagged (oral contrast: stool or fluid)
FLUID_HU = -100.0  # below an air-fluid level: fluid, tagged or not (water ~0 HU)
LEVEL_SPIKE = 4.0  # a level's plane holds this many times the interface of the planes around it
# a vertex normal within 60 degrees of "up" (against gravity) lies on the dependent wall
DEPENDENT_COS = -0.5


def shape_index(k1, k2):
    """Shape index in [0, 1] (Yoshida & Näppi's form), lumen convention.

    SI = 1/2 − arctan2(k1 + k2, k1 − k2) / π with k1 ≥ k2: 1 for a cap bulging into the lumen
    (k1 = k2 < 0), 0.75 for a ridge (k1 = 0 > k2), 0.5 for a symmetric saddle or a flat
    surface, 0 for a cup. The inputs are ordered by value first. NaN where either is NaN.

    Examples
    --------
    >>> shape_index([-0.2, 0.0, 0.1], [-0.2, -0.3, -0.1]).tolist()
    [1.0, 0.75, 0.5]
    """
    a = np.asarray(k1, dtype=np.float64)
    b = np.asarray(k2, dtype=np.float64)
    hi, lo = np.maximum(a, b), np.minimum(a, b)
    return 0.5 - np.arctan2(hi + lo, hi - lo) / np.pi


def curvedness(k1, k2):
    """Curvedness sqrt((k1² + k2²) / 2), in the inputs' unit (mm⁻¹): how strongly curved."""
    a = np.asarray(k1, dtype=np.float64)
    b = np.asarray(k2, dtype=np.float64)
    return np.sqrt((a * a + b * b) / 2.0)


def gravity_direction(position, *, lps_affine=None, synthetic=False):
    """Unit gravity vector in the volume frame (z, y, x), or None if the position is unknown.

    In the DICOM patient frame (LPS, +y posterior) gravity points posterior (+y) for a supine
    patient and anterior (−y) for a prone one; ``lps_affine`` (4×4, voxel (k, j, i) to LPS
    (x, y, z), see docs/workflow.md) carries it into the volume frame. Without an affine the
    volume frame is taken as LPS. Synthetic stores (``synthetic=True``) are rendered in the
    scanner frame, where the table is always at +y (the prone patient is turned instead), so
    gravity is +y for both positions.

    Parameters
    ----------
    position : str
        "supine", "prone" or anything else (unknown).
    lps_affine : (4, 4) array_like, optional, keyword-only
    synthetic : bool, keyword-only

    Returns
    -------
    g : (3,) float64 unit vector, or None.
    """
    pos = str(position or "").lower()
    if pos not in ("supine", "prone"):
        return None
    if synthetic:
        return np.array([0.0, 1.0, 0.0])
    g_lps = np.array([0.0, 1.0 if pos == "supine" else -1.0, 0.0])  # (x, y, z)
    if lps_affine is None:
        return g_lps[::-1].copy()
    A = np.asarray(lps_affine, dtype=np.float64).reshape(4, 4)[:3, :3]  # columns: d(lps)/d(k, j, i)
    g_idx = np.linalg.solve(A, g_lps)  # the voxel-index step along gravity, (k, j, i)
    # the volume frame is origin + index * spacing (axis-aligned), so the direction in mm is
    # the index step times the spacing; spacing is the column norms of A
    g = g_idx * np.linalg.norm(A, axis=0)
    return g / np.linalg.norm(g)


def air_fluid_levels(hu, *, spacing, origin, gravity, min_area_mm2: float = 50.0, reach_mm: float = 2.0):
    """Voxels of flat air–fluid levels: fluid just below air, in a plane of their own.

    Interface voxels are the first non-air voxels (> :data:`FLUID_HU`: tagged or untagged
    fluid) with air (< :data:`AIR_HU`) within ``reach_mm`` above them, against gravity (the
    scanner's blur puts a voxel or two of intermediate HU between the two). A level is a plane
    perpendicular to gravity (which must lie along a volume axis, as in an axial scan) holding
    at least ``min_area_mm2`` of them and at least :data:`LEVEL_SPIKE` times the median of the
    planes 2–6 voxels above it and of those below (the larger): a flat level is a spike in that profile, while curved
    surfaces facing up (the top of a stool ball, the dependent wall, the skin) spread over
    many planes.

    Parameters
    ----------
    hu : (Z, Y, X) array_like
        CT volume, HU.
    spacing, origin : (3,) float, keyword-only
        mm, (z, y, x).
    gravity : (3,) float or None, keyword-only
        From :func:`gravity_direction`; None or oblique: no levels.
    min_area_mm2 : float, keyword-only
        Interface area a plane needs to count as a level (default 50 mm²).
    reach_mm : float, keyword-only
        How far above a tagged voxel the air may start (default 2 mm, at least one voxel).

    Returns
    -------
    points : (M, 3) float64
        Centres of the level voxels in mm (empty if there is none).
    """
    hu = np.asarray(hu)
    if hu.ndim != 3:
        raise ValueError(f"hu must be a 3-D volume, got shape {hu.shape}")
    spacing = np.asarray(spacing, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    if gravity is None:
        return np.empty((0, 3))
    g = np.asarray(gravity, dtype=np.float64)
    axis = int(np.argmax(np.abs(g)))
    if abs(g[axis]) < 0.99:
        return np.empty((0, 3))
    down = 1 if g[axis] > 0 else -1
    reach = max(1, int(np.ceil(reach_mm / spacing[axis] - 1e-9)))
    n = hu.shape[axis]
    if hu.dtype.kind not in "iuf":
        hu = hu.astype(np.float32)
    per_plane_count = _interface_voxels(hu, axis, down, min(reach, n - 1), np.zeros(0, np.bool_))[0]
    pixel_area = float(np.prod(np.delete(spacing, axis)))
    per_plane = per_plane_count * pixel_area
    padded = np.pad(per_plane, 6, constant_values=np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN beyond a thin volume's edge
        above_med = np.nanmedian(np.stack([padded[6 + o : 6 + o + n] for o in (-6, -5, -4, -3, -2)]), axis=0)
        below_med = np.nanmedian(np.stack([padded[6 + o : 6 + o + n] for o in (2, 3, 4, 5, 6)]), axis=0)
    # a spike against both sides (NaN beyond the volume: the side that exists decides)
    base = np.fmax(above_med, below_med)
    planes = np.flatnonzero((per_plane >= min_area_mm2) & ~(per_plane < LEVEL_SPIKE * base))
    keep = np.zeros(hu.shape[axis], dtype=bool)
    keep[planes] = True
    idx = (
        _interface_voxels(hu, axis, down, min(reach, n - 1), keep)[1]
        if len(planes)
        else np.zeros((0, 3), np.int64)
    )
    return origin + idx * spacing


# one pass over the volume instead of ~8 whole-volume bool arrays (5x faster at paper scale).
# An interface voxel: fluid (> FLUID_HU), the voxel one step against gravity not fluid, and air
# (< AIR_HU) within ``reach`` steps against gravity. Returns the count per plane along ``axis``
# and, when ``keep`` is given (a bool per plane), the interface voxels of the kept planes in
# raster (np.argwhere) order.
@njit(cache=True, nogil=True)
def _interface_voxels(hu, axis, down, reach, keep):
    n_z, n_y, n_x = hu.shape
    n = hu.shape[axis]
    counts = np.zeros(n, np.int64)
    collect = keep.shape[0] > 0
    pts = np.zeros((1024, 3), np.int64)
    m = 0
    for z in range(n_z):
        for y in range(n_y):
            for x in range(n_x):
                if not hu[z, y, x] > FLUID_HU:
                    continue
                i = z if axis == 0 else (y if axis == 1 else x)
                if collect and not keep[i]:
                    continue
                j = i - down
                if 0 <= j < n:
                    v = hu[j, y, x] if axis == 0 else (hu[z, j, x] if axis == 1 else hu[z, y, j])
                    if v > FLUID_HU:
                        continue
                hit = False
                for k in range(1, reach + 1):
                    j = i - k * down
                    if 0 <= j < n:
                        v = hu[j, y, x] if axis == 0 else (hu[z, j, x] if axis == 1 else hu[z, y, j])
                        if v < AIR_HU:
                            hit = True
                            break
                if not hit:
                    continue
                counts[i] += 1
                if collect:
                    if m == pts.shape[0]:
                        grown = np.zeros((2 * m, 3), np.int64)
                        grown[:m] = pts
                        pts = grown
                    pts[m, 0], pts[m, 1], pts[m, 2] = z, y, x
                    m += 1
    return counts, pts[:m]


def _cluster_stats(values, labels, n):
    """Mean and SD (population) of per-vertex values over each cluster, NaN ignored."""
    ok = (labels >= 0) & np.isfinite(values)
    lab = labels[ok]
    v = values[ok]
    cnt = np.bincount(lab, minlength=n).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.bincount(lab, weights=v, minlength=n) / cnt
        # two passes: E[v^2] - E[v]^2 loses the SD of a near-constant cluster to cancellation
        var = np.bincount(lab, weights=(v - mean[lab]) ** 2, minlength=n) / cnt
    return mean, np.sqrt(var)


def _tangent_basis(n):
    """Two unit vectors (C, 3) orthogonal to each unit normal n (C, 3) and to each other."""
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(n, u)


def _height(verts, normals, labels, centroid, nbar, lateral_max, axial_max):
    """Height of each cluster above the wall around it, along its mean normal (mm).

    The surrounding wall is the ring of mesh vertices outside the cluster whose distance from
    the cluster's axis (the line through its centroid along the mean normal) lies in
    [R + 0.5, R + 0.5 + max(2, R)] mm, R the cluster's own largest distance from that axis,
    facing the same way (normal within 60° of the mean normal: not the opposite wall) and no
    further than 2R + 5 mm along the axis. Height = the cluster's highest point minus the
    ring's median, both measured along the mean normal. A loop over clusters: each has its
    own ring (a k-d tree ball query per cluster).
    """
    C = len(centroid)
    out = np.full(C, np.nan)
    if C == 0:
        return out
    tree = cKDTree(verts)
    r_in = lateral_max + 0.5
    r_out = r_in + np.maximum(2.0, lateral_max)
    ax_lim = 2.0 * lateral_max + 5.0
    balls = tree.query_ball_point(centroid, np.sqrt(r_out**2 + ax_lim**2))
    for k in range(C):
        idx = np.asarray(balls[k], dtype=np.int64)
        if idx.size == 0:
            continue
        d = verts[idx] - centroid[k]
        axial = d @ nbar[k]
        lateral = np.linalg.norm(d - axial[:, None] * nbar[k], axis=1)
        ring = (
            (labels[idx] != k)
            & (lateral >= r_in[k])
            & (lateral <= r_out[k])
            & (np.abs(axial) <= ax_lim[k])
            & (normals[idx] @ nbar[k] > 0.5)
        )
        if ring.any():
            out[k] = axial_max[k] - float(np.median(axial[ring]))
    return out


def _sample_rays(hu, pts, normals, *, spacing, origin, depths):
    """HU at each point moved ``depths`` mm along −normal: (P, D), trilinear, NaN outside."""
    spacing = np.asarray(spacing, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    d = np.asarray(depths, dtype=np.float64)
    q = pts[:, None, :] - d[None, :, None] * normals[:, None, :]  # (P, D, 3) mm
    idx = (q - origin) / spacing
    shape = np.asarray(hu.shape)
    inside = np.all((idx >= 0) & (idx <= shape - 1), axis=2)
    # linear interpolation reads the int16 HU as doubles, as it would a float32 copy (exact):
    # no whole-volume copy per call
    hu = np.asarray(hu)
    if hu.dtype.kind not in "iuf" or hu.dtype.itemsize > 4:
        hu = hu.astype(np.float32)
    vals = ndimage.map_coordinates(
        hu, idx.reshape(-1, 3).T, order=1, mode="nearest", output=np.float32
    ).reshape(idx.shape[:2])
    return np.where(inside, vals.astype(np.float64), np.nan)


def _checked_inputs(verts, normals, labels, curvature):
    """``verts``, ``normals`` (V, 3), ``labels`` (V,) and the four curvature arrays, as float64/int64."""
    verts = np.asarray(verts, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    nv = len(verts)
    if verts.shape != (nv, 3) or normals.shape != (nv, 3):
        raise ValueError(f"verts and normals must both be (V, 3), got {verts.shape} and {normals.shape}")
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if labels.shape != (nv,):
        raise ValueError(f"labels must have shape ({nv},), got {labels.shape}")
    curv = {}
    for key in ("H", "K", "k1", "k2"):
        if key not in curvature:
            raise ValueError(f"curvature has no {key!r}")
        curv[key] = np.asarray(curvature[key], dtype=np.float64).reshape(-1)
        if curv[key].shape != (nv,):
            raise ValueError(f"curvature {key!r} must have shape ({nv},)")
    return verts, normals, labels, curv


def _shape_statistics(
    out: dict, labels: np.ndarray, curv: dict, count: np.ndarray, area_v: np.ndarray
) -> None:
    """Size and curvature statistics of each of the ``len(count)`` clusters, into ``out``."""
    C = len(count)
    member = labels >= 0
    out["n_vertices"] = count
    out["area_mm2"] = np.bincount(labels[member], weights=area_v[member], minlength=C)
    si = shape_index(curv["k1"], curv["k2"])
    cv = curvedness(curv["k1"], curv["k2"])
    for name, values in (("H", curv["H"]), ("K", curv["K"]), ("shape_index", si), ("curvedness", cv)):
        out[f"mean_{name}"], out[f"sd_{name}"] = _cluster_stats(values, labels, C)


def _cluster_frame(verts: np.ndarray, normals: np.ndarray, labels: np.ndarray, count: np.ndarray):
    """Centroid (C, 3), unit mean normal (C, 3) and each member vertex's offset from its
    cluster's centroid (P, 3), P the member vertices in order."""
    C = len(count)
    member = labels >= 0
    lab = labels[member]
    centroid = np.stack([np.bincount(lab, weights=verts[member, a], minlength=C) for a in range(3)], 1)
    centroid /= np.maximum(count, 1)[:, None]
    nsum = np.stack([np.bincount(lab, weights=normals[member, a], minlength=C) for a in range(3)], 1)
    norm = np.linalg.norm(nsum, axis=1, keepdims=True)
    nbar = np.where(norm > 0, nsum / np.where(norm > 0, norm, 1.0), [[0.0, 0.0, 1.0]])
    rel = verts[member] - centroid[lab]
    return centroid, nbar, rel


def _height_mm(verts, normals, labels, centroid, nbar, rel) -> np.ndarray:
    """Height of each cluster above its surrounding wall (:func:`_height`), (C,) mm."""
    C = len(centroid)
    lab = labels[labels >= 0]
    axial = np.einsum("ij,ij->i", rel, nbar[lab])
    lateral = np.linalg.norm(rel - axial[:, None] * nbar[lab], axis=1)
    lat_max = np.zeros(C)
    np.maximum.at(lat_max, lab, lateral)
    ax_max = np.full(C, -np.inf)
    np.maximum.at(ax_max, lab, axial)
    return _height(verts, normals, labels, centroid, nbar, lat_max, ax_max)


def _elongation(
    labels: np.ndarray, nbar: np.ndarray, rel: np.ndarray, count: np.ndarray, area_v
) -> np.ndarray:
    """Ratio of the principal spreads of each cluster in its tangent plane, (C,) ≥ 1.

    PCA in the tangent plane; each vertex stands for a patch of its own area, whose variance
    (a/12 per axis, a uniform square) keeps a 1-2 vertex cluster finite.
    """
    C = len(count)
    member = labels >= 0
    lab = labels[member]
    u, w = _tangent_basis(nbar)
    pu = np.einsum("ij,ij->i", rel, u[lab])
    pw = np.einsum("ij,ij->i", rel, w[lab])
    suu = np.bincount(lab, weights=pu * pu, minlength=C) / count
    sww = np.bincount(lab, weights=pw * pw, minlength=C) / count
    suw = np.bincount(lab, weights=pu * pw, minlength=C) / count
    reg = np.bincount(lab, weights=area_v[member], minlength=C) / count / 12.0
    half_tr = (suu + sww) / 2.0
    disc = np.sqrt(((suu - sww) / 2.0) ** 2 + suw**2)
    return np.sqrt((half_tr + disc + reg) / (half_tr - disc + reg))


def _attenuation(out: dict, hu, verts, normals, labels, C: int, *, spacing, origin, depths_mm) -> None:
    """HU statistics of each cluster sampled ``depths_mm`` below its surface, into ``out``."""
    member = labels >= 0
    lab = labels[member]
    rays = _sample_rays(hu, verts[member], normals[member], spacing=spacing, origin=origin, depths=depths_mm)
    flat = rays.reshape(-1)
    flab = np.repeat(lab, rays.shape[1])
    out["hu_mean"], out["hu_sd"] = _cluster_stats(flat, np.where(np.isfinite(flat), flab, -1), C)
    n_ok = np.bincount(flab[np.isfinite(flat)], minlength=C).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out["air_fraction"] = np.bincount(flab, weights=flat < AIR_HU, minlength=C) / n_ok
        out["tagged_fraction"] = np.bincount(flab, weights=flat > TAGGED_HU, minlength=C) / n_ok
    step = np.diff(np.asarray(depths_mm, dtype=np.float64))
    if step.size:
        grad = np.abs(np.diff(rays, axis=1)) / step[None, :]  # (P, D-1) HU/mm
        out["texture_hu_per_mm"], _ = _cluster_stats(
            grad.reshape(-1), np.repeat(lab, grad.shape[1]).reshape(-1), C
        )


def _position(out: dict, centroid: np.ndarray, nbar: np.ndarray, *, gravity, fluid_points) -> None:
    """Orientation to gravity and distance to the nearest air–fluid level, into ``out``."""
    if gravity is not None:
        g = np.asarray(gravity, dtype=np.float64)
        g = g / np.linalg.norm(g)
        cos = nbar @ g
        out["normal_gravity_cos"] = cos
        out["dependent"] = (cos <= DEPENDENT_COS).astype(np.float64)
    if fluid_points is not None and len(fluid_points):
        dist, _ = cKDTree(np.asarray(fluid_points, dtype=np.float64)).query(centroid)
        out["fluid_distance_mm"] = dist


def candidate_features(
    verts,
    faces,
    normals,
    labels,
    curvature,
    hu=None,
    *,
    spacing=None,
    origin=None,
    gravity=None,
    fluid_points=None,
    depths_mm=DEPTHS_MM,
    areas=None,
):
    """Features of every candidate (cluster) of a mesh.

    Parameters
    ----------
    verts, normals : (V, 3) array_like of float
        Vertex positions (mm) and unit normals into the lumen, (z, y, x).
    faces : (F, 3) array_like of int
    labels : (V,) array_like of int
        Candidate row of each vertex, −1 for none; rows 0..C−1 (C = labels.max() + 1).
    curvature : mapping
        ``H``, ``K``, ``k1``, ``k2``: (V,) arrays, mm⁻¹ (K mm⁻²), lumen convention; NaN ignored.
    hu : (Z, Y, X) array_like, optional
        Raw CT volume in HU; without it the attenuation features are NaN.
    spacing, origin : (3,) float, keyword-only
        Of ``hu``, mm (required with it).
    gravity : (3,) float or None, keyword-only
        Unit gravity vector in the volume frame (:func:`gravity_direction`); None: the position
        features are NaN.
    fluid_points : (M, 3) array_like, optional, keyword-only
        Air–fluid level voxels (:func:`air_fluid_levels`); none or empty: ``fluid_distance_mm``
        is NaN.
    depths_mm : sequence of float, keyword-only
        Sampling depths below the surface (default :data:`DEPTHS_MM`, 1–3 mm).
    areas : (V,) array_like of float, optional, keyword-only
        :func:`ctc_cad.tasks.candidates.vertex_areas` of the mesh, if already made.

    Returns
    -------
    features : dict of str -> (C,) float64
        Every name of :data:`FEATURES`, in that order.
    """
    verts, normals, labels, curv = _checked_inputs(verts, normals, labels, curvature)
    if areas is not None:
        areas = per_vertex(areas, len(verts), name="areas", nonnegative=True)
    if hu is not None and (spacing is None or origin is None):
        raise ValueError("spacing and origin are required with hu")
    C = int(labels.max()) + 1 if len(verts) else 0
    out = {name: np.full(C, np.nan) for name in FEATURE_NAMES}
    if C == 0:
        return out
    count = np.bincount(labels[labels >= 0], minlength=C).astype(np.float64)
    area_v = vertex_areas(verts, faces) if areas is None else areas
    _shape_statistics(out, labels, curv, count, area_v)
    centroid, nbar, rel = _cluster_frame(verts, normals, labels, count)
    out["height_mm"] = _height_mm(verts, normals, labels, centroid, nbar, rel)
    out["elongation"] = _elongation(labels, nbar, rel, count, area_v)
    if hu is not None:
        _attenuation(out, hu, verts, normals, labels, C, spacing=spacing, origin=origin, depths_mm=depths_mm)
    _position(out, centroid, nbar, gravity=gravity, fluid_points=fluid_points)
    return out
