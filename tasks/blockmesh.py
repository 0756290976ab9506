"""The mesh stage over z-slabs: memory set by the slab, result equal to the whole volume's.

:func:`ctc_cad.tasks.pipeline.prepare_surface` holds the whole volume and its intermediates
(labels, masks, the cleansed copy): about 4-5 bytes of working memory per voxel beyond the
volume itself. :func:`blocked_surface` computes the same mesh slab by slab, reading each slab
(plus a halo of a few slices) through a callable, so a worker holds one slab at a time:

1. **Statistics** per slab (:func:`ctc_cad.tasks.lumenblocks.slab_statistics`): gas and
   tagged-content components labelled on their own, their counts, extents, centroid sums and
   HU histograms, kept as run-length code.
2. **Merge** (:func:`ctc_cad.tasks.lumenblocks.segment_slabs`): the labels joined across the
   slab faces, the statistics merged, and the keep/drop rules of
   :func:`ctc_cad.tasks.lumen.lumen_segmentation` applied to the merged components (the same
   functions). Out come the kept gas and the colonic content as run-length code, and the
   lumen report.
3. **Mesh** per slab (:func:`mesh_slab`): cleansing, the lumen, seam-free marching cubes of
   the slab's cubes and the Deriche gradient at the slab's vertices, on the slab read with
   the halo that cleansing, the lumen dilation and the gradient filter need.
4. **Concatenation** (:func:`merge_slab_meshes`): the canonical merge of
   :func:`ctc_cad.tasks.surface.merge_mesh_blocks`, small components removed, the normals of
   :func:`ctc_cad.tasks.surface.vertex_normals` on the whole mesh.

Every step is exact, so vertices, faces, normals, the lumen report and the colonic-content
runs equal :func:`~ctc_cad.tasks.pipeline.prepare_surface`'s bitwise (docs/surface.md,
"Blocked mesh stage"; ``tests/test_blockmesh.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import lumenblocks as lb
from .lumen import check_colonic_gas, join_cleansed_content, runs_to_mask
from .morphology import box_max
from .surface import (
    DEFAULT_LEVEL,
    NORMAL_EPS,
    _check_triple,
    _check_volume,
    cleanse_halo,
    cleanse_tagged,
    large_component_vertices,
    marching_cubes_block,
    merged_blocks,
    vertex_normals,
)

__all__ = [
    "SLAB_VOXELS",
    "slab_slices_for",
    "slab_plan",
    "mesh_halo",
    "slab_stats",
    "segment",
    "slab_mesh",
    "mesh_slab",
    "merge_slab_meshes",
    "slab_surface_points",
    "blocked_surface",
]

#: Voxels per slab by default (64 slices of 512 x 512): the slab, its halo and the working
#: arrays of one step stay well under a gigabyte (BENCHMARKS.md, "Blocked mesh stage").
SLAB_VOXELS = 64 * 512 * 512

# the options of colonic_lumen that cleansing also takes
_CLEANSE_KEYS = ("tagged_hu", "air_hu", "max_content_hu")


def slab_slices_for(shape, *, slab_voxels: int = SLAB_VOXELS) -> int:
    """Slices per slab: ``slab_voxels`` // (Y * X), at least 8 (the halos stay a minor part)."""
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"shape must be 3 positive sizes, got {shape!r}")
    return max(8, int(slab_voxels) // (int(shape[1]) * int(shape[2])))


def mesh_halo(spacing) -> int:
    """Slices :func:`mesh_slab` reads beyond its slab on each side.

    The gradient filter reads ``filter_halo`` slices around a vertex; each cleansed voxel
    reads ``cleanse_halo`` slices of the CT and of the content mask. That also covers the
    lumen's one-voxel dilation and the cube above the slab's last slice.
    """
    from .deriche import filter_halo

    sp = _check_triple(spacing, "spacing", positive=True)
    return int(max(filter_halo(tuple(sp))[0], 2)) + int(cleanse_halo(tuple(sp))[0])


def mesh_slab(
    hu_ext,
    *,
    ext_z0: int,
    z0: int,
    z1: int,
    n_slices: int,
    gas_runs,
    colonic_runs,
    outside_runs,
    spacing,
    origin=(0.0, 0.0, 0.0),
    level=DEFAULT_LEVEL,
    rim_mm=1.5,
    **options,
):
    """Wall mesh of the cubes whose lower corner lies in slices ``[z0, z1)``, with the gradient.

    Parameters
    ----------
    hu_ext : (Z', Y, X) array
        Uncleansed CT of slices ``[ext_z0, ext_z0 + Z')``: the slab with :func:`mesh_halo`
        slices on each side where the volume (``n_slices`` slices) has them.
    gas_runs, colonic_runs : (R, 4) int32
        The kept gas and the colonic content of the whole volume
        (:func:`ctc_cad.tasks.lumenblocks.segment_slabs`).
    outside_runs : (R, 4) int32
        :func:`ctc_cad.tasks.lumen.outside_mask` of the volume as run-length code (the slabs'
        ``outside_runs`` of the statistics pass).
    spacing, origin : 3 floats
        mm, (z, y, x).
    options
        ``tagged_hu``, ``air_hu``, ``max_content_hu`` as given to the segmentation.

    Returns
    -------
    verts_idx : (N, 3) float64
        Global voxel index coordinates (:func:`ctc_cad.tasks.surface.marching_cubes_block`).
    faces : (F, 3) int64
    gradient : (N, 3) float64
        Deriche gradient (HU/mm) of the cleansed CT at each vertex.
    """
    from .deriche import gradient_at

    hu_ext = _check_volume(hu_ext, "hu_ext")
    sp = _check_triple(spacing, "spacing", positive=True)
    org = _check_triple(origin, "origin")
    e1 = ext_z0 + hu_ext.shape[0]
    need_lo, need_hi = max(z0 - mesh_halo(sp), 0), min(z1 + 1 + mesh_halo(sp), n_slices)
    if ext_z0 > need_lo or e1 < need_hi or not 0 <= z0 < z1 <= n_slices:
        raise ValueError(
            f"hu_ext must hold slices [{need_lo}, {need_hi}) of the slab [{z0}, {z1}), got [{ext_z0}, {e1})"
        )
    lo, hi = (ext_z0, 0, 0), (e1,) + hu_ext.shape[1:]
    kw = {k: options[k] for k in _CLEANSE_KEYS if options.get(k) is not None}
    colonic = runs_to_mask(colonic_runs, lo, hi)
    clean = cleanse_tagged(hu_ext, spacing=tuple(sp), colonic=colonic, rim_mm=rim_mm, **kw)
    lumen = runs_to_mask(gas_runs, lo, hi)
    air_hu = options.get("air_hu", -700.0)

    def outside_of(zs):  # the statistics pass's mask, decoded for those slices
        return runs_to_mask(outside_runs, (ext_z0 + zs.start, 0, 0), (ext_z0 + zs.stop,) + hu_ext.shape[1:])

    join_cleansed_content(lumen, colonic, clean, outside_of, spacing=tuple(sp), rim_mm=rim_mm, air_hu=air_hu)
    del colonic
    # cubes z0 .. z1 - 1 (the last slab: up to the volume's last cube) read slices z0 .. z1,
    # their keep mask the lumen one slice further
    a, b = z0 - ext_z0, min(z1, n_slices - 1) - ext_z0 + 1
    keep = box_max(lumen[max(a - 1, 0) : b + 1], (1, 1, 1))  # the 3x3x3 dilation, fast
    keep = keep[a - max(a - 1, 0) :][: b - a]
    del lumen
    empty = np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float64)
    if b - a < 2 or not keep.any():
        return empty
    verts_idx, faces = marching_cubes_block(clean[a:b], level=level, offset_idx=(z0, 0, 0), keep_mask=keep)
    if len(verts_idx) == 0:
        return empty
    # the points exactly as surface_normals computes them on the whole volume, then shifted by
    # an integer (exact), so every vertex sees the same values and the same gradient
    pts = ((org + verts_idx * sp) - org) / sp
    pts[:, 0] -= ext_z0
    g = gradient_at(clean, pts, spacing=tuple(sp), reading="E")
    return verts_idx, faces, g


def merge_slab_meshes(blocks, *, spacing, origin=(0.0, 0.0, 0.0), min_component_vertices=100, eps=NORMAL_EPS):
    """One canonical mesh from :func:`mesh_slab` results: verts (mm), faces, normals.

    The merge, the small-component removal and the normals are those of
    :func:`ctc_cad.tasks.surface.wall_mesh` and :func:`ctc_cad.tasks.surface.surface_normals`;
    a vertex shared by two slabs has bitwise the same position and gradient in both.
    """
    sp = _check_triple(spacing, "spacing", positive=True)
    org = _check_triple(origin, "origin")
    blocks = list(blocks)
    verts_idx, faces, source = merged_blocks([(v, f) for v, f, _ in blocks])
    grad = np.concatenate([g for _, _, g in blocks]) if blocks else np.zeros((0, 3))
    grad = grad[source]
    if min_component_vertices > 0 and len(faces):
        keep = large_component_vertices(verts_idx, faces, min_vertices=min_component_vertices)
        new_index = np.cumsum(keep) - 1
        faces = new_index[faces[keep[faces[:, 0]]]]
        verts_idx, grad = verts_idx[keep], grad[keep]
    elif min_component_vertices > 0:
        verts_idx, grad = verts_idx[:0], grad[:0]
    verts = org + verts_idx * sp
    if len(verts) == 0:
        return verts, faces, np.zeros((0, 3), np.float64)
    return verts, faces, vertex_normals(verts, faces, gradient=grad, eps=eps)


def slab_surface_points(
    blocks, plan, *, spacing, origin=(0.0, 0.0, 0.0), min_component_vertices=100, eps=NORMAL_EPS
):
    """:func:`merge_slab_meshes`' vertices (mm), faces and normals without its canonical
    numbering, for what reads the mesh by position only (the PSF sigma's edge profile), so
    that it can run beside the merge instead of after it.

    The same vertices bit for bit (positions and normals), the same triangles and the same
    small components removed, in another numbering: the slabs' vertices in slab order, one
    copy of each vertex two slabs share. Cheaper than the merge: only the vertices on the
    plane between two slabs can have a copy (each slab's own are distinct: marching cubes
    gives one vertex per cube edge, and never puts one on a voxel corner,
    ``tasks.surface._conditioned``), so only those are matched, and no canonical order is
    sorted.

    Parameters
    ----------
    blocks : list of (verts_idx, faces, gradient)
        :func:`mesh_slab` results in ``plan``'s order.
    plan : list of (z0, z1)
        The slabs they were made for (:func:`slab_plan`); a vertex outside its slab's
        ``[z0, z1]`` is an error.

    Returns
    -------
    verts : (V, 3) float64
    faces : (F, 3) int64
    normals : (V, 3) float64
    """
    sp = _check_triple(spacing, "spacing", positive=True)
    org = _check_triple(origin, "origin")
    blocks, plan = list(blocks), [(int(a), int(b)) for a, b in plan]
    if len(blocks) != len(plan):
        raise ValueError(f"{len(blocks)} slab meshes for a plan of {len(plan)} slabs")
    empty = np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float64)
    sizes = [len(v) for v, _, _ in blocks]
    n = int(sum(sizes))
    if n == 0:
        return empty
    start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    for (v, _, _), (z0, z1) in zip(blocks, plan, strict=True):
        v = np.asarray(v, np.float64).reshape(-1, 3)
        if len(v) and (v[:, 0].min() < z0 or v[:, 0].max() > z1):
            raise ValueError(f"a slab mesh's vertices lie outside its slab [{z0}, {z1}] of the plan")
    verts_idx = np.concatenate([np.asarray(v, np.float64).reshape(-1, 3) for v, _, _ in blocks])
    grad = np.concatenate([np.asarray(g, np.float64).reshape(-1, 3) for _, _, g in blocks])
    faces = np.concatenate(
        [np.asarray(f, np.int64).reshape(-1, 3) + start[i] for i, (_, f, _) in enumerate(blocks)]
    )
    remap = np.arange(n, dtype=np.int64)
    for i in range(len(plan) - 1):
        z = float(plan[i][1])  # the plane slab i's last cubes share with slab i + 1's first
        a = start[i] + np.flatnonzero(verts_idx[start[i] : start[i + 1], 0] == z)
        b = start[i + 1] + np.flatnonzero(verts_idx[start[i + 1] : start[i + 2], 0] == z)
        if len(a) == 0 or len(b) == 0:
            continue
        both = np.concatenate([a, b])
        order = np.lexsort((verts_idx[both, 2], verts_idx[both, 1]))
        s = both[order]
        same = np.flatnonzero(np.all(verts_idx[s[1:], 1:] == verts_idx[s[:-1], 1:], axis=1))
        # a pair is one row of each slab (a slab's own vertices are distinct): the later
        # slab's copy points to the earlier's (itself final: the slabs go in order)
        first, second = np.minimum(s[same], s[same + 1]), np.maximum(s[same], s[same + 1])
        remap[second] = remap[first]
    faces = remap[faces]  # the copies are no face's corner now: unused, so dropped below
    # the faces merged_blocks drops: a corner twice (none on these meshes; duplicate faces
    # cannot occur, every cube being one slab's)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    if min_component_vertices > 0:
        keep = large_component_vertices(verts_idx, faces, min_vertices=min_component_vertices)
    else:  # every vertex but the copies, as the merge keeps them
        keep = remap == np.arange(n)
    new_index = np.cumsum(keep) - 1
    faces = new_index[faces[keep[faces[:, 0]]]]
    verts = org + verts_idx[keep] * sp
    grad = grad[keep]
    if len(verts) == 0:
        return empty
    # (vertex_normals' weak-gradient rows do not depend on the numbering)
    return verts, faces, vertex_normals(verts, faces, gradient=grad, eps=eps)


def blocked_surface(
    read: Callable,
    shape,
    *,
    spacing,
    origin=(0.0, 0.0, 0.0),
    slab_slices: int | None = None,
    level=None,
    **options,
) -> dict:
    """:func:`ctc_cad.tasks.pipeline.prepare_surface` slab by slab (the module doc), without
    ``clean``: the mesh, normals, lumen report and colonic-content runs, bitwise the same.

    Parameters
    ----------
    read : callable
        ``read(lo, hi)`` -> the uncleansed CT box ``[lo, hi)`` (z, y, x) as a numpy array; every
        read is whole (y, x) planes of at most a slab plus its halo (the streak rule near metal
        reads a slab plus ``streak_mm``).
    shape : 3 ints
        The volume's shape (z, y, x).
    spacing, origin : 3 floats
        mm, (z, y, x).
    slab_slices : int, optional
        Slices per slab; default :func:`slab_slices_for` the shape.
    options
        Options of :func:`ctc_cad.tasks.lumen.lumen_segmentation` (and ``rim_mm``).

    Returns
    -------
    dict with ``verts`` (V, 3) mm, ``faces`` (F, 3), ``normals`` (V, 3), ``lumen_report`` and
    ``colonic_tagged`` ((R, 4) int32 runs), as :func:`~ctc_cad.tasks.pipeline.prepare_surface`.

    Raises
    ------
    ctc_cad.tasks.lumen.NoColonicGasError
        (a ValueError) when the volume has no colonic gas.
    """
    shape = tuple(int(s) for s in shape)
    sp = _check_triple(spacing, "spacing", positive=True)
    ranges = slab_plan(shape, slab_slices)
    slabs = [slab_stats(read, shape, z0, z1, **options) for z0, z1 in ranges]
    seg = segment(slabs, read=read, shape=shape, spacing=sp, origin=origin, **options)
    del slabs
    blocks = [
        slab_mesh(read, shape, z0, z1, seg, spacing=sp, origin=origin, level=level, **options)
        for z0, z1 in ranges
    ]
    verts, faces, normals = merge_slab_meshes(blocks, spacing=sp, origin=origin)
    return {
        "verts": verts,
        "faces": faces,
        "normals": normals,
        "lumen_report": seg["report"],
        "colonic_tagged": seg["colonic_runs"],
    }


# The four steps of blocked_surface, each a pure function of what the steps before it return
# (and of what it reads), so the workflow runs them as tasks (the slabs of steps 1 and 3 in
# parallel) and gets the same mesh bit for bit.


def slab_plan(shape, slab_slices: int | None = None) -> list[tuple[int, int]]:
    """The slabs ``[z0, z1)`` of :func:`blocked_surface` (default :func:`slab_slices_for`)."""
    shape = tuple(int(s) for s in shape)
    return [(int(a), int(b)) for a, b in lb.slab_ranges(shape[0], slab_slices or slab_slices_for(shape))]


_STAT_KEYS = ("air_hu", "body_hu", "tagged_hu", "max_content_hu", "metal_hu")


def slab_stats(read: Callable, shape, z0: int, z1: int, **options) -> dict:
    """Step 1 for one slab: :func:`~ctc_cad.tasks.lumenblocks.slab_statistics`, read with its
    halo (``options``: those of :func:`blocked_surface`; the statistics take their HU levels)."""
    shape = tuple(int(s) for s in shape)
    kw = {k: options[k] for k in _STAT_KEYS if k in options}
    e0, e1 = max(z0 - lb.SLAB_HALO, 0), min(z1 + lb.SLAB_HALO, shape[0])
    return lb.slab_statistics(read((e0, 0, 0), (e1, shape[1], shape[2])), z0=z0, z1=z1, ext_z0=e0, **kw)


def segment(slabs: list, *, read: Callable, shape, spacing, origin=(0.0, 0.0, 0.0), **options) -> dict:
    """Step 2: the slabs' statistics (every slab, in z order) merged and the lumen rules applied
    (:func:`~ctc_cad.tasks.lumenblocks.segment_slabs`): ``gas_runs``, ``colonic_runs``,
    ``outside_runs`` (run-length code of the whole volume) and the lumen ``report``.

    Raises
    ------
    ctc_cad.tasks.lumen.NoColonicGasError
        The volume has no colonic gas.
    """
    slabs = list(slabs)
    seg_kw = {k: v for k, v in options.items() if k != "rim_mm"}
    seg = lb.segment_slabs(slabs, read=read, shape=tuple(shape), spacing=spacing, origin=origin, **seg_kw)
    seg["outside_runs"] = np.concatenate([s["outside_runs"] for s in slabs])
    check_colonic_gas(seg["report"])
    return seg


def slab_mesh(
    read: Callable,
    shape,
    z0: int,
    z1: int,
    seg: dict,
    *,
    spacing,
    origin=(0.0, 0.0, 0.0),
    level=None,
    **options,
):
    """Step 3 for one slab: :func:`mesh_slab`, read with :func:`mesh_halo` (``seg``:
    :func:`segment`'s result). Step 4 is :func:`merge_slab_meshes` of every slab's."""
    shape = tuple(int(s) for s in shape)
    sp = _check_triple(spacing, "spacing", positive=True)
    kw = {k: options[k] for k in ("rim_mm", *_CLEANSE_KEYS) if k in options}
    kw["level"] = DEFAULT_LEVEL if level is None else level
    halo = mesh_halo(sp)
    e0, e1 = max(z0 - halo, 0), min(z1 + 1 + halo, shape[0])
    hu = read((e0, 0, 0), (e1, shape[1], shape[2]))
    runs = {k: seg[k] for k in ("gas_runs", "colonic_runs", "outside_runs")}
    return mesh_slab(hu, ext_z0=e0, z0=z0, z1=z1, n_slices=shape[0], spacing=sp, origin=origin, **runs, **kw)
