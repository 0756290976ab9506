"""Colon-wall surface: tagged-fluid cleansing, lumen mask, seam-free chunked marching cubes,
vertex normals into the lumen (Huang, Summers & Hara 2005, §2.2.1).

Pipeline on one CT volume (HU, axes (z, y, x), spacing in mm)::

    clean = cleanse_tagged(hu, spacing=spacing)          # tagged fluid/stool -> air
    lumen = lumen_mask(clean, spacing=spacing)           # insufflated colonic air
    verts, faces = wall_mesh(clean, spacing=spacing, origin=origin, lumen=lumen)
    normals = surface_normals(clean, verts, faces, spacing=spacing, origin=origin)

The mesh is taken from the grayscale CT at the air/tissue midpoint (not from a binary mask),
restricted to the lumen's boundary, wound so that the geometric normal
``np.cross(v1 - v0, v2 - v0)`` of the (z, y, x) vertex rows points into the lumen (toward lower
HU). Meshing in blocks gives bitwise the same mesh as meshing the whole volume (see
:func:`merge_mesh_blocks` and docs/surface.md for the argument).

Public functions: :func:`cleanse_tagged`, :func:`cleanse_halo`, :func:`lumen_mask`,
:func:`marching_cubes_block`, :func:`merge_mesh_blocks`, :func:`remove_small_components`,
:func:`wall_mesh`, :func:`mesh_vertex_normals`, :func:`vertex_normals`,
:func:`surface_normals`.

References
----------
T. Lewiner, H. Lopes, A. W. Vieira, G. Tavares, "Efficient implementation of Marching Cubes'
cases with topological guarantees", J. Graphics Tools 8(2), 2003.
J. Näppi, H. Yoshida, "Fully automated three-dimensional detection of polyps in fecal-tagging
CT colonography", Acad. Radiol. 14(3), 2007.
A. Huang, R. M. Summers, A. K. Hara, "Surface curvature estimation for automatic colonic polyp
detection", Proc. SPIE 5746, 2005.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit
from scipy import ndimage

from .morphology import bounding_box, box_max

__all__ = [
    "DEFAULT_LEVEL",
    "NORMAL_EPS",
    "cleanse_tagged",
    "cleanse_halo",
    "lumen_mask",
    "marching_cubes_block",
    "merge_mesh_blocks",
    "merged_blocks",
    "remove_small_components",
    "large_component_vertices",
    "wall_mesh",
    "mesh_vertex_normals",
    "canonical_face_normals",
    "vertex_normals",
    "surface_normals",
]

#: Iso-level in HU: midpoint of lumen air (-1000) and colon wall soft tissue (about +40), which
#: is where a blurred step crosses its true edge (docs/surface.md).
DEFAULT_LEVEL = -480.0

#: Gradient floor (HU/mm) below which the gradient normal is not trusted; the same floor as
#: ``isosurface.DEFAULT_EPS`` (1 % of a blurred air/wall edge seen through the kernels).
NORMAL_EPS = 3.0

# Marching-cubes input conditioning (HU). Values are clipped to level +- _CLIP_HU and pushed at
# least _PUSH_HU away from the level, so every edge crossing sits at a fraction t with
# 1/2049 <= t <= 2048/2049 of its edge: far enough from the corners that float32 block-local
# coordinates never round onto a corner, which makes vertex identification exact.
_CLIP_HU = 2048.0
_PUSH_HU = 1.0
_MAX_BLOCK = 2048  # float32 ulp at 2048 is 2.4e-4 < 1/2049: see above
_DBL_EPS = float(np.spacing(1.0))  # the weight floor skimage's Lewiner code uses

# Cube corner offsets (z, y, x) for the centre-vertex weights, in skimage's corner order.
_CORNERS = np.array(
    [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0], [1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]], dtype=np.int64
)


# ---- input checks ----------------------------------------------------------------------------


def _check_volume(hu, name="hu"):
    arr = np.asarray(hu)
    if arr.ndim != 3:
        raise ValueError(f"{name} must be a 3-D (z, y, x) array, got shape {arr.shape}")
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be a numeric array, got dtype {arr.dtype}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _check_triple(value, name, positive=False):
    try:
        t = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers (z, y, x), got {value!r}") from None
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"{name} must be 3 finite numbers (z, y, x), got {value!r}")
    if positive and np.any(t <= 0):
        raise ValueError(f"{name} must be positive, got {value!r}")
    return t


def _check_mesh(verts, faces):
    v = np.asarray(verts, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {v.shape}")
    f = np.asarray(faces)
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu":
        raise ValueError(f"faces must be an integer (F, 3) array, got {f.dtype} {f.shape}")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("faces refer to vertices that do not exist")
    return v, f


def _ellipsoid(radii):
    """Boolean ellipsoidal footprint with semi-axes ``radii`` voxels (z, y, x)."""
    rz, ry, rx = (int(r) for r in radii)
    z, y, x = np.ogrid[-rz : rz + 1, -ry : ry + 1, -rx : rx + 1]
    return (z / max(rz, 0.5)) ** 2 + (y / max(ry, 0.5)) ** 2 + (x / max(rx, 0.5)) ** 2 <= 1.0


# ---- tagged-fluid cleansing ------------------------------------------------------------------


def cleanse_halo(spacing=None, *, rim_mm=1.5):
    """Voxel radius (hz, hy, hx) of the neighbourhood :func:`cleanse_tagged` reads.

    Given the colonic mask, the cleansed value of a voxel depends only on the input and the mask
    within this many voxels of it, so a block cleansed with at least this halo (and the same
    block of the mask) equals the same block of the cleansed whole volume.
    """
    r = _rim_voxels(spacing, rim_mm)
    return tuple(int(v) + 2 for v in r)  # rim dilation after the opening (radius 1 + 1)


def _rim_voxels(spacing, rim_mm):
    if not np.isfinite(rim_mm) or rim_mm <= 0:
        raise ValueError(f"rim_mm must be a positive number of mm, got {rim_mm!r}")
    sp = np.ones(3) if spacing is None else _check_triple(spacing, "spacing", positive=True)
    # at least one voxel so the partial-volume layer is always caught; at most two so the
    # operation stays local (cleanse_halo <= 4 voxels)
    return np.clip(np.rint(rim_mm / sp), 1, 2).astype(int)


def cleanse_tagged(
    hu,
    *,
    spacing=None,
    colonic=None,
    tagged_hu=200.0,
    air_hu=-700.0,
    tissue_hu=40.0,
    air_value=-1000.0,
    rim_mm=1.5,
    max_content_hu=2000.0,
):
    """Map colonic tagged fluid/stool and its partial-volume rim to air (electronic cleansing).

    Only *colonic* tagged voxels are removed: those in ``colonic``, by default the tagged
    content in contact with colonic gas found by
    :func:`ctc_cad.tasks.lumen.lumen_segmentation` (a global decision, by connectivity). Bone,
    metal, bladder or vascular contrast are not in it and are never changed. Given
    ``colonic``, the rules are local (the output at a voxel depends on the input and on
    ``colonic`` within :func:`cleanse_halo` voxels), so a region with that halo, and the same
    region of the mask, cleanses exactly like the whole volume. It applies
    the rules of :func:`_cleanse_in_place` (docs/surface.md, "Tagged fluid and stool").

    Parameters
    ----------
    hu : (Z, Y, X) array
        CT in HU.
    spacing : 3 floats, optional
        Voxel spacing (dz, dy, dx) in mm; ``None`` treats voxels as 1 mm cubes.
    colonic : (Z, Y, X) bool, optional
        The colonic tagged voxels (``lumen_segmentation(...)["colonic_tagged"]``, or its region
        for a region of the volume). Default: computed from ``hu`` itself (whole volume only).
    tagged_hu : float
        Tagged material is brighter than this (Näppi & Yoshida 2007 use > 100 HU).
    max_content_hu : float
        Voxels brighter than this (metal, dense cortex) are never changed.
    air_hu, tissue_hu, air_value : float
        Air threshold, soft-tissue level and the value written for air, HU.
    rim_mm : float
        Width of the partial-volume rim, mm (about 2-3 PSF sigmas).

    Returns
    -------
    clean : (Z, Y, X) float32
        Cleansed CT (a copy; the input is not modified).
    """
    hu = _check_volume(hu)
    if not tissue_hu < tagged_hu:
        raise ValueError(f"tissue_hu ({tissue_hu}) must be below tagged_hu ({tagged_hu})")
    if not air_value < tissue_hu:
        raise ValueError(f"air_value ({air_value}) must be below tissue_hu ({tissue_hu})")
    r = _rim_voxels(spacing, rim_mm)
    if colonic is None:
        from .lumen import lumen_segmentation

        sp = (1.0, 1.0, 1.0) if spacing is None else spacing
        colonic = lumen_segmentation(
            hu, spacing=sp, tagged_hu=tagged_hu, air_hu=air_hu, max_content_hu=max_content_hu
        )["colonic_tagged"]
    colonic = np.asarray(colonic)
    if colonic.shape != hu.shape or colonic.dtype != bool:
        raise ValueError(
            f"colonic must be a bool array of shape {hu.shape}, got {colonic.dtype} {colonic.shape}"
        )
    result = np.array(hu, dtype=np.float32)
    if not colonic.any():
        return result
    # every change lies within the rim of the colonic voxels and reads within the rim of those
    # (plus 2 voxels for the opening): work in that box only, the same result, much faster
    first, last = bounding_box(colonic)  # type: ignore[misc]  # colonic.any() above
    pad = 2 * r + 3
    lo = np.maximum(first - pad, 0)
    hi = np.minimum(last + pad + 1, colonic.shape)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    levels = (tagged_hu, air_hu, tissue_hu, air_value, max_content_hu)
    _cleanse_in_place(result[box], colonic[box], r, *levels)  # result[box] is a view
    return result


def _cleanse_in_place(out, tagged, r, tagged_hu, air_hu, tissue_hu, air_value, max_content_hu):
    """The cleansing rules on ``out`` (float32, written in place), ``tagged`` its colonic mask.

    1. Tagged = ``colonic``. Protected = the other tagged-looking voxels (``hu > tagged_hu``
       opened with the 6-neighbour cross, :func:`ctc_cad.tasks.lumen.tagged_mask`) and every
       voxel above ``max_content_hu``: rules 3 and 4 never change them.
    2. Zone = tagged dilated by ``rim_mm`` (ellipsoid, 1-2 voxels per axis).
    3. Zone voxels within ``rim_mm`` of air (``hu < air_hu``): set to ``air_value``. This erases
       the air-fluid level and its partial-volume sheet, whose intermediate values would
       otherwise look like a tissue surface.
    4. Other zone voxels brighter than ``tissue_hu`` (the tissue/fluid interface under the
       fluid): two-material unmixing, ``air + (T - v) / (T - tissue) * (tissue - air)``
       clipped to [air, tissue], with T the local tagged level (brightest tagged voxel within
       the rim). Soft tissue keeps its value, pure fluid becomes air and
       the tissue/fluid midpoint becomes the air/tissue midpoint, so the wall surface under the
       fluid stays where it was.

    What is lost: the wall within ``rim_mm`` of the air-fluid-wall contact line (rule 3 carves
    a groove about ``rim_mm`` deep there); tagged layers thinner than 3 voxels; untagged fluid
    and stool (they look like tissue); the unmixing assumes two materials per voxel.
    """
    from .lumen import tagged_mask

    protected = (tagged_mask(out, tagged_hu=tagged_hu) & ~tagged) | (out > max_content_hu)
    foot = _ellipsoid(r)
    zone = ndimage.binary_dilation(tagged, structure=foot) & ~protected
    near_air = ndimage.binary_dilation(out < air_hu, structure=foot)
    # local tagged level: the brightest tagged voxel within the rim. It reads low in thin or
    # small pools (the edge blur reaches their middle) and high with noise; either way the
    # wall under the fluid moves by about 0.75 mm x the relative error of (T - tissue)
    t_level = ndimage.maximum_filter(
        np.where(tagged, out, -np.inf).astype(np.float32), footprint=foot, mode="nearest"
    )
    t_level = np.maximum(t_level, tagged_hu)
    unmix = zone & ~near_air & (out > tissue_hu)
    v = out[unmix].astype(np.float64)
    t = t_level[unmix].astype(np.float64)
    frac_tissue = np.clip((t - v) / (t - tissue_hu), 0.0, 1.0)
    out[unmix] = air_value + frac_tissue * (tissue_hu - air_value)
    out[zone & near_air] = air_value


# ---- lumen -----------------------------------------------------------------------------------


def lumen_mask(
    hu,
    *,
    spacing,
    air_hu=-700.0,
    body_hu=-300.0,
    min_volume_mm3=100.0,
    min_fraction=0.1,
    lung_hu=-920.0,
    stomach_mm=60.0,
):
    """Colonic gas of an already cleansed CT (the gas rules of
    :func:`ctc_cad.tasks.lumen.lumen_segmentation`, without content and without a report).

    For an uncleansed CT use :func:`ctc_cad.tasks.lumen.colonic_lumen`, which also decides
    which tagged voxels are colonic content and reports every gas component.

    Rules: outside air (non-body voxels connected slice by slice to the slice border) is
    excluded; the remaining gas ``hu < air_hu`` is split into 6-connected components;
    components under ``min_volume_mm3`` (noise pockets), with median HU above ``lung_hu``
    (lungs) or smaller than ``min_fraction`` of the largest (small bowel) are dropped, and so
    is, when lungs are present, a component under half the largest within ``stomach_mm`` (z) of
    them (stomach; ``None`` disables).

    Parameters
    ----------
    hu : (Z, Y, X) array
        Cleansed CT in HU.
    spacing : 3 floats
        Voxel spacing (dz, dy, dx), mm.

    Returns
    -------
    lumen : (Z, Y, X) bool
    """
    from .lumen import lumen_segmentation

    return lumen_segmentation(
        hu,
        spacing=spacing,
        air_hu=air_hu,
        body_hu=body_hu,
        tagged_hu=None,
        min_volume_mm3=min_volume_mm3,
        min_fraction=min_fraction,
        lung_hu=lung_hu,
        stomach_mm=stomach_mm,
    )["gas"]


# ---- marching cubes --------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _mask_shift():
    """Which voxel of a cube skimage's ``mask`` gates: 0 (lower corner) or 1 (upper corner).

    Probed once on a 3x3x3 volume rather than trusted from the source, since the semantics are
    undocumented.
    """
    from skimage.measure import marching_cubes

    vol = np.zeros((3, 3, 3), np.float32)
    vol[1, 1, 1] = 1.0
    m = np.zeros(vol.shape, bool)
    m[2, 2, 2] = True  # upper corner of cube (1, 1, 1), not a lower corner of any cube
    try:
        verts = marching_cubes(vol, 0.5, mask=m)[0]
    except RuntimeError:
        verts = np.zeros((0, 3))
    if len(verts) and np.all(verts >= 1.0):
        return 1
    return 0


def _conditioned(block, level):
    """Block values relative to ``level`` (float32): clipped, and pushed >= _PUSH_HU from 0.

    Pointwise, so a voxel gets the same value in every block. float32 subtraction is correctly
    rounded, so the sign of ``v - level`` (which decides inside/outside) is exact.
    """
    src = np.ascontiguousarray(block)
    d = np.empty(src.shape, np.float32)
    _condition(src.reshape(-1), d.reshape(-1), np.float32(level), np.float32(_CLIP_HU), np.float32(_PUSH_HU))
    return d


# one pass instead of five whole-block numpy operations; float32 throughout, as numpy did
@njit(cache=True, nogil=True)
def _condition(src, out, level, clip, push):
    for i in range(src.shape[0]):
        v = np.float32(src[i]) - level
        if v > clip:
            v = clip
        elif v < -clip:
            v = -clip
        if v > 0 and v < push:
            v = push
        elif v <= 0 and v > -push:
            v = -push
        out[i] = v


def _cube_keep(keep_mask):
    """(Z-1, Y-1, X-1) bool: cubes with at least one of their 8 corners in ``keep_mask``."""
    k = keep_mask
    c = np.zeros(tuple(s - 1 for s in k.shape), dtype=bool)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                c |= k[dz : k.shape[0] - 1 + dz, dy : k.shape[1] - 1 + dy, dx : k.shape[2] - 1 + dx]
    return c


def marching_cubes_block(hu_block, *, level=DEFAULT_LEVEL, offset_idx=(0, 0, 0), keep_mask=None):
    """Lewiner marching cubes of one block, vertices in *global* voxel index coordinates.

    The block's cubes are those with their lower corner in ``[0, shape - 1)``; a partition of
    the volume into blocks that overlap by one voxel gives every cube to exactly one block.
    Vertex positions are recomputed in float64 from the block's values (not taken from
    skimage's float32 block-local output), so a vertex on a face shared by two blocks gets
    bitwise the same coordinates from both.

    Parameters
    ----------
    hu_block : (Z, Y, X) array
        CT values in HU (converted to float32, as skimage does). Each side at most 2049.
    level : float
        Iso-level, HU.
    offset_idx : 3 ints
        Global voxel index of ``hu_block[0, 0, 0]``.
    keep_mask : (Z, Y, X) bool, optional
        Only cubes with at least one corner in the mask are triangulated.

    Returns
    -------
    verts_idx : (N, 3) float64
        Global voxel index coordinates (z, y, x). Each vertex lies on a voxel edge (two integer
        coordinates) or, for Lewiner's interior vertex, strictly inside one cube.
    faces : (F, 3) int64
        Triangles, wound so that ``np.cross(v1 - v0, v2 - v0)`` points toward lower values.
    """
    from skimage.measure import marching_cubes

    block = _check_volume(hu_block, "hu_block")
    off = np.asarray(offset_idx)
    if off.shape != (3,) or off.dtype.kind not in "iu":
        raise ValueError(f"offset_idx must be 3 integers, got {offset_idx!r}")
    off = off.astype(np.int64)
    if max(block.shape) > _MAX_BLOCK + 1:
        raise ValueError(
            f"hu_block sides must be at most {_MAX_BLOCK + 1} voxels, got {block.shape}; mesh in blocks"
        )
    if not np.isfinite(level):
        raise ValueError(f"level must be a finite number, got {level!r}")
    empty = (np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64))
    if min(block.shape) < 2:
        return empty
    d = _conditioned(block, level)
    mask = None
    if keep_mask is not None:
        keep_mask = np.asarray(keep_mask)
        if keep_mask.shape != block.shape or keep_mask.dtype != bool:
            raise ValueError(
                f"keep_mask must be a bool array of shape {block.shape}, "
                f"got {keep_mask.dtype} {keep_mask.shape}"
            )
        cubes = _cube_keep(keep_mask)
        if not cubes.any():
            return empty
        s = _mask_shift()
        mask = np.zeros(block.shape, dtype=bool)
        mask[s : s + cubes.shape[0], s : s + cubes.shape[1], s : s + cubes.shape[2]] = cubes
    if d.min() > 0 or d.max() < 0:
        return empty
    try:
        loc32, faces, _, _ = marching_cubes(
            d, 0.0, gradient_direction="ascent", allow_degenerate=True, method="lewiner", mask=mask
        )
    except RuntimeError:  # no surface in the (masked) block
        return empty
    loc = np.asarray(loc32, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return _exact_positions(loc, d, off), faces


def _exact_positions(loc, d, off):
    """Global float64 vertex positions recomputed from the block's conditioned values ``d``.

    The integer corner is made global *before* the fraction is added: ``(corner + off) + t``
    rounds the same way in every block, ``(corner + t) + off`` would not.
    """
    base = np.floor(loc)
    is_int = loc == base
    n_int = is_int.sum(axis=1)
    edge = n_int == 2
    centre = n_int == 0
    if not np.all(edge | centre):  # excluded by the conditioning; guard against a new skimage
        raise RuntimeError("marching cubes vertex is neither on a voxel edge nor inside a cube")
    out = np.empty_like(loc)
    dd = d  # float32 values, gathered and widened to float64 below

    # edge vertices: linear interpolation along the one fractional axis
    b = base[edge].astype(np.int64)
    axis = np.argmin(is_int[edge], axis=1)
    step = np.zeros_like(b)
    step[np.arange(len(b)), axis] = 1
    hi = b + step
    va = dd[b[:, 0], b[:, 1], b[:, 2]].astype(np.float64)
    vb = dd[hi[:, 0], hi[:, 1], hi[:, 2]].astype(np.float64)
    t = va / (va - vb)
    pe = (b + off).astype(np.float64)
    pe[np.arange(len(b)), axis] += t
    out[edge] = pe

    # interior vertices: skimage's inverse-distance weighted corner average, summed in a fixed
    # order so the result does not depend on array layout
    c = base[centre].astype(np.int64)
    num = np.zeros((len(c), 3))
    den = np.zeros(len(c))
    for corner in _CORNERS:
        q = c + corner
        w = 1.0 / (_DBL_EPS + np.abs(dd[q[:, 0], q[:, 1], q[:, 2]].astype(np.float64)))
        num += w[:, None] * corner
        den += w
    out[centre] = (c + off).astype(np.float64) + num / den[:, None]

    if len(loc) and np.max(np.abs(out - off - loc)) > 1e-3:
        raise RuntimeError("recomputed marching cubes vertices disagree with skimage's")
    return out


def merge_mesh_blocks(blocks):
    """Merge per-block meshes into one canonical mesh.

    Vertices shared by blocks have bitwise identical global coordinates
    (:func:`marching_cubes_block`) and are identified exactly. The result is canonical:
    vertices sorted lexicographically by (z, y, x), each face rotated so its smallest index
    comes first (orientation kept), duplicate and degenerate faces removed, faces sorted. So it
    does not depend on the block size or the block order.

    Parameters
    ----------
    blocks : iterable of (verts (N_i, 3) float, faces (F_i, 3) int)

    Returns
    -------
    verts : (V, 3) float64
    faces : (F, 3) int64
    """
    verts, faces, _ = merged_blocks(blocks)
    return verts, faces


def merged_blocks(blocks):
    """:func:`merge_mesh_blocks`, also returning, for each merged vertex, the row of the
    concatenated block vertices it came from (the first of its bitwise-equal copies), so
    per-vertex values computed in the blocks follow the merge.

    Returns
    -------
    verts : (V, 3) float64
    faces : (F, 3) int64
    source : (V,) int64
    """
    vs, fs, n = [], [], 0
    for item in blocks:
        try:
            v, f = item
        except (TypeError, ValueError):
            raise ValueError("blocks must be (verts, faces) pairs") from None
        v, f = _check_mesh(v, f)
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    if n == 0:
        return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    verts = np.concatenate(vs)
    faces = np.concatenate(fs)
    order = np.lexsort((verts[:, 2], verts[:, 1], verts[:, 0]))
    sv = verts[order]
    new = np.ones(len(sv), dtype=bool)
    new[1:] = np.any(sv[1:] != sv[:-1], axis=1)
    rank = np.cumsum(new) - 1
    remap = np.empty(len(verts), np.int64)
    remap[order] = rank
    faces = remap[faces]
    return sv[new], _canonical_faces(faces), order[new]


def _canonical_faces(faces):
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    if len(faces) == 0:
        return faces.reshape(0, 3).astype(np.int64)
    k = np.argmin(faces, axis=1)
    idx = (k[:, None] + np.arange(3)[None, :]) % 3
    faces = np.take_along_axis(faces, idx, axis=1).astype(np.int64)
    # the distinct rows in lexicographic order, as np.unique(faces, axis=0) gives them (its
    # sort of the rows as records took half a second on a paper-scale mesh): one int64 key
    # per row when every index fits in 21 bits, else a three-key sort
    if int(faces.max()) < 1 << 21:
        key = np.sort((faces[:, 0] << 42) | (faces[:, 1] << 21) | faces[:, 2])
        key = key[np.r_[True, key[1:] != key[:-1]]]  # (np.unique's hash table: 10x slower)
        mask = (1 << 21) - 1
        return np.column_stack([key >> 42, (key >> 21) & mask, key & mask])
    order = np.lexsort((faces[:, 2], faces[:, 1], faces[:, 0]))
    faces = faces[order]
    new = np.ones(len(faces), dtype=bool)
    new[1:] = np.any(faces[1:] != faces[:-1], axis=1)
    return faces[new]


def remove_small_components(verts, faces, *, min_vertices=100):
    """Drop connected mesh components with fewer than ``min_vertices`` vertices.

    Unreferenced vertices are dropped too. Vertex and face order are kept (a canonical mesh
    stays canonical).

    Returns
    -------
    verts : (V', 3) float64
    faces : (F', 3) int64
    """
    verts, faces = _check_mesh(verts, faces)
    if len(faces) == 0:
        return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64)
    keep_v = large_component_vertices(verts, faces, min_vertices=min_vertices)
    keep_f = keep_v[faces[:, 0]]
    new_index = np.cumsum(keep_v) - 1
    return verts[keep_v], new_index[faces[keep_f]]


def large_component_vertices(verts, faces, *, min_vertices=100):
    """(V,) bool: the vertices :func:`remove_small_components` keeps (in components of at
    least ``min_vertices`` vertices, and referenced by a face)."""
    verts, faces = _check_mesh(verts, faces)
    nv = len(verts)
    if len(faces) == 0:
        return np.zeros(nv, dtype=bool)
    # the faces' components by union-find, compiled and without the GIL (scipy's sparse graph
    # and connected_components took 0.06 s of the mesh merge's 0.33, this 0.01)
    comp = _face_components(np.ascontiguousarray(faces, dtype=np.int64), nv)
    used = np.zeros(nv, dtype=bool)
    used[faces.ravel()] = True
    size = np.bincount(comp[used], minlength=nv)
    return used & (size[comp] >= min_vertices)


@njit(cache=True, nogil=True)
def _face_components(faces, nv):
    """(V,) the smallest vertex index of each vertex's component (faces joining their corners)."""
    parent = np.arange(nv)
    for t in range(faces.shape[0]):
        for k in range(2):  # sides (0, 1) and (1, 2) join all three corners
            a, b = faces[t, k], faces[t, k + 1]
            while parent[a] != a:  # path halving
                parent[a] = parent[parent[a]]
                a = parent[a]
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a < b:
                parent[b] = a
            elif b < a:
                parent[a] = b
    for i in range(nv):  # roots are smaller than their members: one pass in order
        parent[i] = parent[parent[i]]
    return parent


def _block_starts(n_cubes, size):
    return list(range(0, max(n_cubes, 1), size))


def wall_mesh(
    hu,
    *,
    spacing,
    origin=(0.0, 0.0, 0.0),
    level=DEFAULT_LEVEL,
    lumen=None,
    block_shape=None,
    min_component_vertices=100,
):
    """Colon-wall triangle mesh from the grayscale (cleansed) CT, vertices in mm.

    Marching cubes at ``level`` on the CT itself (sub-voxel edge positions, no binary-mask
    bias), kept where a cube has a corner in the lumen dilated by one voxel (3x3x3), meshed in
    blocks and merged canonically (identical for any ``block_shape``), then components with
    fewer than ``min_component_vertices`` vertices removed.

    Parameters
    ----------
    hu : (Z, Y, X) array
        Cleansed CT in HU (:func:`cleanse_tagged`).
    spacing, origin : 3 floats
        Voxel spacing and position of voxel (0, 0, 0), mm, (z, y, x).
    level : float
        Iso-level, HU (default: air/tissue midpoint, :data:`DEFAULT_LEVEL`).
    lumen : (Z, Y, X) bool, optional
        Lumen mask; computed with :func:`lumen_mask` when omitted.
    block_shape : 3 ints, optional
        Cubes per block along (z, y, x); default one block (at most 2048 per side).
    min_component_vertices : int
        Smaller disconnected pieces (noise bubbles) are removed; 0 keeps all.

    Returns
    -------
    verts : (V, 3) float64
        Vertex positions in mm, ``origin + index * spacing``, sorted by (z, y, x) index.
    faces : (F, 3) int64
        Triangles; ``np.cross(v1 - v0, v2 - v0)`` points into the lumen (toward lower HU).
    """
    hu = _check_volume(hu)
    sp = _check_triple(spacing, "spacing", positive=True)
    org = _check_triple(origin, "origin")
    if lumen is None:
        lumen = lumen_mask(hu, spacing=sp)
    lumen = np.asarray(lumen)
    if lumen.shape != hu.shape or lumen.dtype != bool:
        raise ValueError(f"lumen must be a bool array of shape {hu.shape}, got {lumen.dtype} {lumen.shape}")
    if block_shape is None:
        bs = np.full(3, _MAX_BLOCK)
    else:
        bs = np.asarray(block_shape)
        if bs.shape != (3,) or bs.dtype.kind not in "iu" or np.any(bs < 1) or np.any(bs > _MAX_BLOCK):
            raise ValueError(f"block_shape must be 3 integers in 1..{_MAX_BLOCK}, got {block_shape!r}")
    keep = box_max(lumen, (1, 1, 1))  # the 3x3x3 dilation, fast
    n_cubes = [s - 1 for s in hu.shape]
    blocks = []
    for z0 in _block_starts(n_cubes[0], int(bs[0])):
        for y0 in _block_starts(n_cubes[1], int(bs[1])):
            for x0 in _block_starts(n_cubes[2], int(bs[2])):
                sl = tuple(
                    slice(a, min(a + int(b), n) + 1)
                    for a, b, n in zip((z0, y0, x0), bs, n_cubes, strict=True)
                )
                sub = keep[sl]
                if not sub.any():
                    continue
                blocks.append(
                    marching_cubes_block(hu[sl], level=level, offset_idx=(z0, y0, x0), keep_mask=sub)
                )
    verts_idx, faces = merge_mesh_blocks(blocks)
    if min_component_vertices > 0:
        verts_idx, faces = remove_small_components(verts_idx, faces, min_vertices=min_component_vertices)
    return org + verts_idx * sp, faces


# ---- normals ---------------------------------------------------------------------------------


def mesh_vertex_normals(verts, faces):
    """Area-weighted average of the incident face normals, unit length.

    With the winding of :func:`wall_mesh` these point into the lumen. Vertices without a face
    (or whose faces have zero total area) get NaN.

    Parameters
    ----------
    verts : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    normals : (V, 3) float64
    """
    verts, faces = _check_mesh(verts, faces)
    acc = np.zeros_like(verts)
    if len(faces):
        _add_face_normals(np.ascontiguousarray(verts), np.ascontiguousarray(faces, dtype=np.int64), acc)
    norm = np.linalg.norm(acc, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = acc / norm[:, None]
    out[norm == 0] = np.nan
    return out


@njit(cache=True, nogil=True)
def _add_face_normals(verts, faces, acc):
    # acc[v] += the cross product (v1 - v0) x (v2 - v0) of every face at v (twice its area:
    # area weighting for free), bit for bit as np.cross and np.add.at over the faces' first,
    # then second, then third corners would sum them (np.add.at took a tenth of the mesh merge)
    for i in range(3):
        for t in range(faces.shape[0]):
            a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
            u0, u1, u2 = verts[b, 0] - verts[a, 0], verts[b, 1] - verts[a, 1], verts[b, 2] - verts[a, 2]
            w0, w1, w2 = verts[c, 0] - verts[a, 0], verts[c, 1] - verts[a, 1], verts[c, 2] - verts[a, 2]
            v = faces[t, i]
            acc[v, 0] += u1 * w2 - u2 * w1
            acc[v, 1] += u2 * w0 - u0 * w2
            acc[v, 2] += u0 * w1 - u1 * w0


def canonical_face_normals(verts, faces, rows):
    """:func:`mesh_vertex_normals` at the vertices ``rows`` as it reads on the mesh's canonical
    numbering (:func:`merged_blocks`: vertices in (z, y, x) order, each face rotated to its
    first corner and the faces in lexicographic order), bit for bit, whatever the numbering of
    ``verts`` and ``faces``: a vertex's face normals are summed in an order set by position
    only. A mesh that is canonical already gets exactly its :func:`mesh_vertex_normals` rows.

    Parameters
    ----------
    verts : (V, 3) float
        Distinct vertex positions.
    faces : (F, 3) int
    rows : (R,) int
        The vertices wanted.

    Returns
    -------
    normals : (R, 3) float64
        NaN where a vertex has no face (or zero total area).
    """
    verts, faces = _check_mesh(verts, faces)
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    if len(rows) == 0:
        return np.zeros((0, 3), np.float64)
    wanted = np.zeros(len(verts), dtype=bool)
    wanted[rows] = True
    sub = faces[wanted[faces].any(axis=1)]
    # the corners' order by position is the canonical numbering's order among them
    ids = np.unique(sub)
    rank = np.empty(len(verts), np.int64)
    rank[ids[np.lexsort((verts[ids, 2], verts[ids, 1], verts[ids, 0]))]] = np.arange(len(ids))
    r = rank[sub]
    k = np.argmin(r, axis=1)
    turn = (k[:, None] + np.arange(3)[None, :]) % 3
    sub, r = np.take_along_axis(sub, turn, axis=1), np.take_along_axis(r, turn, axis=1)
    sub = np.ascontiguousarray(sub[np.lexsort((r[:, 2], r[:, 1], r[:, 0]))])
    acc = np.zeros_like(verts)
    _add_face_normals(np.ascontiguousarray(verts), sub, acc)
    acc = acc[rows]
    norm = np.linalg.norm(acc, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = acc / norm[:, None]
    out[norm == 0] = np.nan
    return out


def vertex_normals(verts, faces, *, gradient=None, eps=NORMAL_EPS):
    """Unit vertex normals into the lumen (paper §2.2.1 step 2).

    Where the volume gradient at the vertex has ``|g| > eps``, ``n = -g / |g|`` (toward lower
    HU, the lumen). Elsewhere, and everywhere when ``gradient`` is None, the normal is the
    area-weighted average of the 1-ring's face normals (:func:`mesh_vertex_normals`), which the
    mesh winding orients into the lumen; with a gradient, those few are summed in the
    canonical mesh's order whatever the numbering (:func:`canonical_face_normals`).

    Parameters
    ----------
    verts : (V, 3) float
        Vertex positions, mm.
    faces : (F, 3) int
    gradient : (V, 3) float, optional
        Gradient at each vertex in HU/mm, (z, y, x).
    eps : float
        Gradient floor, HU/mm.

    Returns
    -------
    normals : (V, 3) float64
    """
    verts, faces = _check_mesh(verts, faces)
    if gradient is None:
        return mesh_vertex_normals(verts, faces)
    g = np.asarray(gradient, dtype=np.float64)
    if g.shape != verts.shape:
        raise ValueError(f"gradient must have shape {verts.shape}, got {g.shape}")
    if not np.isfinite(eps) or eps < 0:
        raise ValueError(f"eps must be a non-negative number, got {eps!r}")
    gn = np.linalg.norm(g, axis=1)
    ok = np.isfinite(gn) & (gn > eps)
    out = np.empty_like(verts)
    out[ok] = -g[ok] / gn[ok, None]
    # the few weak ones from the faces, summed in the canonical order: on a canonical mesh
    # mesh_vertex_normals' rows, on any other numbering the same bits
    weak = np.flatnonzero(~ok)
    out[weak] = canonical_face_normals(verts, faces, weak)
    return out


def surface_normals(
    hu, verts_mm, faces, *, spacing, origin=(0.0, 0.0, 0.0), eps=NORMAL_EPS, reading="E", gradient_fn=None
):
    """Vertex normals into the lumen from the Deriche gradient of the CT at the vertices.

    Parameters
    ----------
    hu : (Z, Y, X) array
        The (cleansed) CT the mesh was taken from.
    verts_mm : (V, 3) float
        Vertex positions, mm.
    faces : (F, 3) int
    spacing, origin : 3 floats
        mm, (z, y, x).
    eps : float
        Gradient floor, HU/mm (see :func:`vertex_normals`).
    reading : str
        Deriche alpha reading passed to ``gradient_at``.
    gradient_fn : callable, optional
        ``gradient_fn(volume, points_idx, *, spacing, reading)`` -> (V, 3) HU/mm; default
        :func:`ctc_cad.tasks.deriche.gradient_at`.

    Returns
    -------
    normals : (V, 3) float64
    """
    hu = _check_volume(hu)
    sp = _check_triple(spacing, "spacing", positive=True)
    org = _check_triple(origin, "origin")
    verts, faces = _check_mesh(verts_mm, faces)
    if gradient_fn is None:
        from .deriche import gradient_at as gradient_fn
    if len(verts) == 0:
        return np.zeros((0, 3), np.float64)
    g = gradient_fn(hu, (verts - org) / sp, spacing=tuple(sp), reading=reading)
    return vertex_normals(verts, faces, gradient=g, eps=eps)
