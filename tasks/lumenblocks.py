"""The anatomy-aware lumen (:mod:`ctc_cad.tasks.lumen`) computed over z-slabs.

:func:`ctc_cad.tasks.lumen.lumen_segmentation` labels the whole volume. Here each slab of whole
(y, x) planes is labelled on its own (:func:`slab_statistics`), and the labels are merged across
the slab faces (:func:`merge_slab_labels`): a small union-find (``scipy.sparse.csgraph``
connected components) over the label pairs that touch across each face, 6-connected for gas,
26-connected for tagged content. No new dependency is needed (dask-image's ``ndmeasure.label``
does the same on a dask array, but it would be one more dependency and it numbers the merged
labels in its own order).

Why z-slabs and not 3-D blocks: the keep/drop rules must be *exactly* those of the whole
volume. Three things make slabs the natural cut:

- outside air is labelled slice by slice, so a slab computes it with no halo;
- the merged labels get the whole volume's numbers: ``ndimage.label`` numbers components by
  their first voxel in raster order, and with slabs of whole planes raster order is slab
  order, so a merged component's number is the rank of its first (slab, local label). The
  content rule keeps, at every content voxel, the *largest* gas label within reach
  (:func:`ctc_cad.tasks.lumen.content_pairs`), so the numbers matter;
- every per-component statistic the rules read merges exactly: voxel counts, first and last
  slice, sums of voxel indices (integers, exact in float64), the median HU (from per-slab
  value histograms), the voxels near metal (per slab, with the metal within ``streak_mm``).

A slab keeps its labels as run-length code with a label per run (20 bytes a run, far less than
the labels themselves), so the later passes (metal distance, content contact) decode any
z-range again without the volume. The result is the whole volume's: the kept gas and the colonic content as
run-length code (:func:`ctc_cad.tasks.lumen.mask_to_runs` rows) and the lumen report, equal
to :func:`~ctc_cad.tasks.lumen.lumen_segmentation`'s (``tests/test_blockmesh.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from .lumen import (
    MAX_CONTENT_HU,
    METAL_HU,
    GasComponents,
    _check_segmentation_args,
    _near_metal_counts,
    classify_gas,
    contact_reach,
    content_pairs,
    fill_runs,
    gas_components,
    keep_pieces,
    lumen_report,
    outside_mask,
    tagged_mask,
)
from .morphology import bounding_box
from .surface import _check_volume

__all__ = [
    "SLAB_HALO",
    "slab_ranges",
    "labels_to_runs",
    "runs_to_labels",
    "slab_statistics",
    "merge_slab_labels",
    "segment_slabs",
]

#: Slices a slab is read with on each side for its statistics: the tagged opening reads 2.
SLAB_HALO = 2

_CUBE = np.ones((3, 3, 3), dtype=bool)


def slab_ranges(n_slices: int, slab_slices: int) -> list[tuple[int, int]]:
    """Half-open slice ranges ``[z0, z1)`` of at most ``slab_slices`` slices covering the volume."""
    if int(slab_slices) != slab_slices or slab_slices < 1:
        raise ValueError(f"slab_slices must be a positive integer, got {slab_slices!r}")
    if n_slices < 1:
        raise ValueError(f"the volume needs at least one slice, got {n_slices}")
    s = int(slab_slices)
    return [(z, min(z + s, n_slices)) for z in range(0, n_slices, s)]


def labels_to_runs(labels: np.ndarray, *, z0: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Run-length code of a label volume along x.

    Returns
    -------
    runs : (R, 4) int32
        Rows ``z, y, x0, x1`` (x1 exclusive, z offset by ``z0``), in (z, y, x) order: the rows
        :func:`ctc_cad.tasks.lumen.mask_to_runs` gives for ``labels > 0`` when no two labels
        touch along x (true of connected-component labels).
    values : (R,) int32
        The label of each run.
    """
    lab = np.asarray(labels)
    if lab.ndim != 3 or lab.dtype.kind not in "iu":
        raise ValueError(f"labels must be a 3-D integer array, got {lab.dtype} {lab.shape}")
    z_n, y_n, x_n = lab.shape
    flat = lab.reshape(-1, x_n)
    rows = np.flatnonzero(flat.any(axis=1))  # only rows with labels (a fifth of a CT's rows)
    sub = flat[rows]
    pad = np.zeros((len(rows), x_n + 2), dtype=lab.dtype)
    pad[:, 1:-1] = sub
    r, xs = np.nonzero(pad[:, 1:] != pad[:, :-1])  # (rows, X + 1): a run starts or ends at x
    del pad
    # a labelled run starts at a change and ends at the next change of the same row
    start = xs < x_n
    start[start] = sub[r[start], xs[start]] != 0
    idx = np.flatnonzero(start)
    zs, ys = np.divmod(rows[r[idx]], y_n)
    runs = np.stack([zs + z0, ys, xs[idx], xs[idx + 1]], axis=1).astype(np.int32)
    return runs.reshape(-1, 4), sub[r[idx], xs[idx]].astype(np.int32)


def runs_to_labels(runs, values, lo, hi) -> np.ndarray:
    """The box ``[lo, hi)`` of a volume coded by :func:`labels_to_runs` (values 0 elsewhere).

    Returns
    -------
    labels : (hi - lo) int32
    """
    r = np.asarray(runs).reshape(-1, 4).astype(np.int64)
    v = np.asarray(values, dtype=np.int64).reshape(-1)
    lo = np.asarray(lo, dtype=np.int64)
    hi = np.asarray(hi, dtype=np.int64)
    if len(v) != len(r) or lo.shape != (3,) or hi.shape != (3,) or np.any(hi < lo):
        raise ValueError("runs and values must match, lo and hi be 3 indices with lo <= hi")
    shape = tuple(int(s) for s in hi - lo)
    sel = (r[:, 0] >= lo[0]) & (r[:, 0] < hi[0]) & (r[:, 1] >= lo[1]) & (r[:, 1] < hi[1]) & (v != 0)
    r, v = r[sel], v[sel]
    x0 = np.clip(r[:, 2] - lo[2], 0, shape[2])
    x1 = np.clip(r[:, 3] - lo[2], 0, shape[2])
    ok = x1 > x0
    r, v, x0, x1 = r[ok], v[ok], x0[ok], x1[ok]
    return fill_runs(shape, r[:, 0] - lo[0], r[:, 1] - lo[1], x0, x1, v, np.int32)


def _value_histogram(hu, labels):
    """Unique (label, HU value) pairs of the labelled voxels with their counts, sorted."""
    m = labels > 0
    lab = labels[m]
    val = hu[m]
    del m
    order = np.lexsort((val, lab))
    lab, val = lab[order], val[order]
    new = np.ones(len(lab), dtype=bool)
    new[1:] = (lab[1:] != lab[:-1]) | (val[1:] != val[:-1])
    first = np.flatnonzero(new)
    counts = np.diff(np.append(first, len(lab)))
    return lab[first].astype(np.int64), val[first], counts.astype(np.int64)


def _labelled(mask, structure, z0):
    # label the mask's bounding box only: components lie inside it, and raster order (hence
    # the numbering) is the same in the box as in the slab
    lab, n = np.zeros(mask.shape, np.int32), 0
    box = bounding_box(mask)
    if box is not None:
        sub = tuple(slice(int(a), int(b) + 1) for a, b in zip(*box, strict=True))
        lab[sub], n = ndimage.label(mask[sub], structure=structure)
    runs, values = labels_to_runs(lab, z0=z0)
    return lab, n, {"n": n, "runs": runs, "values": values, "first": lab[0].copy(), "last": lab[-1].copy()}


def slab_statistics(
    hu_ext,
    *,
    z0: int,
    z1: int,
    ext_z0: int,
    air_hu=-700.0,
    body_hu=-300.0,
    tagged_hu: float | None = 200.0,
    max_content_hu=MAX_CONTENT_HU,
    metal_hu=METAL_HU,
) -> dict:
    """Gas and content components of the slab ``[z0, z1)``, labelled on their own.

    Parameters
    ----------
    hu_ext : (Z', Y, X) array
        CT in HU (uncleansed) of slices ``[ext_z0, ext_z0 + Z')``: the slab with
        :data:`SLAB_HALO` slices on each side where the volume has them.
    z0, z1, ext_z0 : int
        The slab's slices and the first slice of ``hu_ext`` (global indices).

    Returns
    -------
    dict
        ``z0``, ``z1``; ``gas`` and ``content``: ``n`` local labels, ``runs`` (R, 4) int32 and
        ``values`` (R,) of their run-length code (global z), ``first``/``last`` (Y, X) labels of
        the slab's first and last slice; ``gas_stats`` (:class:`~ctc_cad.tasks.lumen.GasComponents`
        of the local labels, global z), ``histogram`` (label, value, count) of the gas HU,
        ``content_counts``, ``metal_slices`` (global indices of slices with metal).
    """
    hu_ext = _check_volume(hu_ext, "hu_ext")
    a, b = z0 - ext_z0, z1 - ext_z0
    if not (0 <= a < b <= hu_ext.shape[0]):
        raise ValueError(
            f"the slab [{z0}, {z1}) must lie in hu_ext's slices [{ext_z0}, {ext_z0 + len(hu_ext)})"
        )
    core = hu_ext[a:b]
    outside = outside_mask(core, body_hu=body_hu)
    air = core < air_hu
    n_out_air = int(np.count_nonzero(air & outside))
    # kept for the mesh pass, which needs the outside air again near the content (slice-wise,
    # so the slabs' masks together are the volume's)
    out_runs, _ = labels_to_runs(outside.view(np.uint8), z0=z0)
    lab, n, gas = _labelled(air & ~outside, None, z0)
    del air, outside
    out = {"z0": z0, "z1": z1, "gas": gas, "outside_runs": out_runs}
    out["gas_stats"] = gas_components(lab, n, n_outside_air=n_out_air, z0=z0)
    out["histogram"] = _value_histogram(core, lab)
    del lab
    out["metal_slices"] = np.flatnonzero((core > metal_hu).any(axis=(1, 2))) + z0
    if tagged_hu is not None:
        # the opening on the slab with its halo, then the slab's own content voxels
        t_open = tagged_mask(hu_ext, tagged_hu=tagged_hu)[a:b] & (core <= max_content_hu)
        t_lab, n_t, content = _labelled(t_open, _CUBE, z0)
        del t_open
        out["content"] = content
        out["content_counts"] = _run_counts(content["runs"], content["values"], n_t, t_lab.size)
    return out


def _run_counts(runs, values, n, size):
    """Voxels per label 0..n of a label volume of ``size`` voxels from its run-length code
    (``np.bincount(labels.ravel())`` without another pass over the volume)."""
    lengths = (runs[:, 3].astype(np.int64) - runs[:, 2]).astype(np.float64)  # exact below 2**53
    counts = np.bincount(values, weights=lengths, minlength=n + 1).astype(np.int64)
    counts[0] = size - counts[1:].sum()
    return counts


def _face_pairs(below, above, diagonal):
    """(P, 2) label pairs touching across a face: same (y, x), or also (y +- 1, x +- 1)."""
    shifts = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)] if diagonal else [(0, 0)]
    y_n, x_n = below.shape
    out = []
    for dy, dx in shifts:
        a = below[max(dy, 0) : y_n + min(dy, 0), max(dx, 0) : x_n + min(dx, 0)]
        b = above[max(-dy, 0) : y_n + min(-dy, 0), max(-dx, 0) : x_n + min(-dx, 0)]
        m = (a > 0) & (b > 0)
        out.append(np.stack([a[m], b[m]], axis=1))
    return np.unique(np.concatenate(out), axis=0)


def merge_slab_labels(parts: list[dict], *, diagonal: bool) -> tuple[list[np.ndarray], int]:
    """Global labels of slab-local labels: union-find across the slab faces.

    Parameters
    ----------
    parts : list of dict
        Per slab, in z order, ``n``, ``first``, ``last`` (:func:`slab_statistics`'s ``gas`` or
        ``content``).
    diagonal : bool
        26-connectivity across a face (content) rather than 6 (gas).

    Returns
    -------
    luts : list of (n_s + 1,) int64
        Per slab, the global label of each local label (0 -> 0). Global labels are numbered
        as ``ndimage.label`` numbers the whole volume: by first voxel in raster order.
    n : int
        Number of global labels.
    """
    sizes = np.array([p["n"] for p in parts], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    n_nodes = int(offsets[-1])
    if n_nodes == 0:
        return [np.zeros(1, np.int64) for _ in parts], 0
    edges = [np.zeros((0, 2), np.int64)]
    for s in range(len(parts) - 1):
        pairs = _face_pairs(parts[s]["last"], parts[s + 1]["first"], diagonal).astype(np.int64)
        edges.append(np.stack([pairs[:, 0] - 1 + offsets[s], pairs[:, 1] - 1 + offsets[s + 1]], axis=1))
    e = np.concatenate(edges)
    graph = sparse.coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(n_nodes, n_nodes))
    n_comp, comp = csgraph.connected_components(graph, directed=False)
    # node ids run in (slab, local label) order, which is raster order of first voxels: a
    # component's first voxel is its smallest node
    first = np.full(n_comp, n_nodes, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n_nodes))
    rank = np.empty(n_comp, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(n_comp)
    glob = rank[comp] + 1
    luts = [np.concatenate([[0], glob[offsets[s] : offsets[s + 1]]]) for s in range(len(parts))]
    return luts, int(n_comp)


def _merged_gas(slabs, luts, n) -> GasComponents:
    counts = np.zeros(n + 1, np.int64)
    zmin = np.full(n + 1, np.iinfo(np.int64).max)
    zmax = np.full(n + 1, -1, np.int64)
    sums = np.zeros((n + 1, 3))
    n_out = 0
    for s, lut in zip(slabs, luts, strict=True):
        g = s["gas_stats"]
        np.add.at(counts, lut[1:], g.counts[1:])
        np.minimum.at(zmin, lut[1:], g.zmin[1:])
        np.maximum.at(zmax, lut[1:], g.zmax[1:])
        np.add.at(sums, lut[1:], g.coord_sums[1:])  # integer sums: exact in any order
        n_out += g.n_outside_air
    zmin[0] = zmax[0] = 0
    return GasComponents(counts, zmin, zmax, sums, n_out)


def _median_lookup(slabs, luts):
    """``median_of(i)``: the median HU of global gas component i, exactly ``np.median``'s."""
    lab = np.concatenate([lut[s["histogram"][0]] for s, lut in zip(slabs, luts, strict=True)])
    val = np.concatenate([s["histogram"][1] for s in slabs])
    dtype = val.dtype  # the CT's own: np.median averages the middle two in it
    cnt = np.concatenate([s["histogram"][2] for s in slabs])
    order = np.lexsort((val, lab))
    lab, val, cnt = lab[order], val[order], cnt[order]

    def median_of(i):
        a, b = np.searchsorted(lab, [i, i + 1])
        cum = np.cumsum(cnt[a:b])
        total = int(cum[-1])
        lo, hi = np.searchsorted(cum, [(total - 1) // 2, total // 2], side="right")
        # the middle one or two values, averaged the way np.median averages them
        return np.median(
            np.array([val[a + lo], val[a + hi]] if total % 2 == 0 else [val[a + lo]], dtype=dtype)
        )

    return median_of


def _near_metal(slabs, luts, n, read, shape, sp, streak_mm, metal_hu):
    """Voxels of each global gas component within ``streak_mm`` of metal, slab by slab."""
    metal_z = np.concatenate([s["metal_slices"] for s in slabs])
    if len(metal_z) == 0:
        return None
    pad = int(np.ceil(streak_mm / sp[0]))
    near = np.zeros(n + 1, np.int64)
    for s, lut in zip(slabs, luts, strict=True):
        z0, z1 = s["z0"], s["z1"]
        if not np.any((metal_z >= z0 - pad) & (metal_z < z1 + pad)):
            continue
        e0, e1 = max(z0 - pad, 0), min(z1 + pad, shape[0])
        metal = read((e0, 0, 0), (e1, shape[1], shape[2])) > metal_hu
        g = s["gas"]
        lab = np.zeros(metal.shape, dtype=np.int32)
        lab[z0 - e0 : z1 - e0] = runs_to_labels(g["runs"], g["values"], (z0, 0, 0), (z1, shape[1], shape[2]))
        local = _near_metal_counts(lab, g["n"], metal, sp, streak_mm, core=slice(z0 - e0, z1 - e0))
        np.add.at(near, lut[1:], local[1:])
    return near


def _slab_runs(slabs, key, luts, z0, z1, lut_filter):
    """Run-length code (runs, global values) of one component kind over slices ``[z0, z1)``."""
    runs, values = [], []
    for s, lut in zip(slabs, luts, strict=True):
        if s["z1"] <= z0 or s["z0"] >= z1:
            continue
        part = s[key]
        v = lut_filter[lut[part["values"]]]
        m = (v != 0) & (part["runs"][:, 0] >= z0) & (part["runs"][:, 0] < z1)
        runs.append(part["runs"][m])
        values.append(v[m])
    if not runs:
        return np.zeros((0, 4), np.int32), np.zeros(0, np.int64)
    return np.concatenate(runs), np.concatenate(values)


def _pairs(slabs, g_luts, t_luts, cand, n_gas, shape, sp, contact_mm):
    """Content-gas contact pairs of :func:`ctc_cad.tasks.lumen.content_pairs`, slab by slab."""
    reach = contact_reach(sp, contact_mm)
    cand_lut = np.zeros(n_gas + 1, np.int64)
    cand_lut[cand] = cand
    out = [np.zeros((0, 2), np.int64)]
    for s, t_lut in zip(slabs, t_luts, strict=True):
        z0, z1 = s["z0"], s["z1"]
        e0, e1 = max(z0 - int(reach[0]), 0), min(z1 + int(reach[0]), shape[0])
        c = s["content"]
        c_runs, c_vals = c["runs"], t_lut[c["values"]]
        c_runs = c_runs[c_vals != 0]
        if len(c_runs) == 0:
            continue
        # only the (y, x) box of the content plus the reach: nothing else can pair (the box
        # read off the runs, so only it is decoded)
        y_lo, y_hi = int(c_runs[:, 1].min()), int(c_runs[:, 1].max())
        x_lo, x_hi = int(c_runs[:, 2].min()), int(c_runs[:, 3].max()) - 1
        lo = (e0, max(y_lo - int(reach[1]), 0), max(x_lo - int(reach[2]), 0))
        hi = (e1, min(y_hi + int(reach[1]) + 1, shape[1]), min(x_hi + int(reach[2]) + 1, shape[2]))
        t = np.zeros((e1 - e0, hi[1] - lo[1], hi[2] - lo[2]), np.int32)
        t[z0 - e0 : z1 - e0] = runs_to_labels(c["runs"], c_vals, (z0, lo[1], lo[2]), (z1, hi[1], hi[2]))
        runs, vals = _slab_runs(slabs, "gas", g_luts, e0, e1, cand_lut)
        out.append(content_pairs(runs_to_labels(runs, vals, lo, hi), t, cand, reach).astype(np.int64))
    return np.unique(np.concatenate(out), axis=0)


def segment_slabs(
    slabs: list[dict],
    *,
    read: Callable,
    shape,
    spacing,
    origin=(0.0, 0.0, 0.0),
    air_hu=-700.0,
    body_hu=-300.0,
    tagged_hu: float | None = 200.0,
    max_content_hu=MAX_CONTENT_HU,
    metal_hu=METAL_HU,
    min_volume_mm3=100.0,
    min_fraction=0.1,
    lung_hu: float | None = -920.0,
    contact_mm=2.5,
    streak_mm=40.0,
    stomach_mm: float | None = 60.0,
    lung_min_mm3=2000.0,
) -> dict:
    """The lumen rules of :func:`ctc_cad.tasks.lumen.lumen_segmentation` on merged slabs.

    Parameters
    ----------
    slabs : list of dict
        :func:`slab_statistics` of consecutive slabs covering the volume, in z order.
    read : callable
        ``read(lo, hi)`` -> the CT box ``[lo, hi)`` (z, y, x); only read where there is metal
        (the streak rule's distance).
    shape : 3 ints
        The volume's shape.
    Other parameters: as :func:`~ctc_cad.tasks.lumen.lumen_segmentation`.

    Returns
    -------
    dict
        ``gas_runs`` and ``colonic_runs`` ((R, 4) int32, :func:`~ctc_cad.tasks.lumen.mask_to_runs`
        of the kept gas and of the colonic content), ``report`` (the lumen report).
    """
    sp, org = _check_segmentation_args(
        spacing, origin, air_hu, body_hu, tagged_hu, max_content_hu, min_fraction
    )
    if not slabs or slabs[0]["z0"] != 0 or slabs[-1]["z1"] != shape[0]:
        raise ValueError("slabs must cover the volume's slices in order")
    g_luts, n = merge_slab_labels([s["gas"] for s in slabs], diagonal=False)
    gas = _merged_gas(slabs, g_luts, n)
    near = _near_metal(slabs, g_luts, n, read, shape, sp, streak_mm, metal_hu)
    median_of = _median_lookup(slabs, g_luts)
    reason, cand = classify_gas(
        gas,
        vox_mm3=float(np.prod(sp)),
        min_volume_mm3=min_volume_mm3,
        near_metal=near,
        median_of=median_of,
        lung_hu=lung_hu,
        lung_min_mm3=lung_min_mm3,
    )
    t_luts, t_counts, pairs = None, np.zeros(1, np.int64), np.zeros((0, 2), np.int64)
    if tagged_hu is not None and len(cand):
        t_luts, n_t = merge_slab_labels([s["content"] for s in slabs], diagonal=True)
        t_counts = np.zeros(n_t + 1, np.int64)
        for s, lut in zip(slabs, t_luts, strict=True):
            np.add.at(t_counts, lut[1:], s["content_counts"][1:])
        pairs = _pairs(slabs, g_luts, t_luts, cand, n, shape, sp, contact_mm)
    kept, keep_gas, keep_t = keep_pieces(
        gas, reason, cand, pairs, t_counts, sp=sp, org=org, min_fraction=min_fraction, stomach_mm=stomach_mm
    )
    gas_runs = _slab_runs(slabs, "gas", g_luts, 0, shape[0], keep_gas.astype(np.int64))[0]
    colonic_runs = np.zeros((0, 4), np.int32)
    if t_luts is not None:
        colonic_runs = _slab_runs(slabs, "content", t_luts, 0, shape[0], keep_t.astype(np.int64))[0]
    report = lumen_report(gas, reason, kept, sp=sp, org=org)
    return {"gas_runs": gas_runs, "colonic_runs": colonic_runs, "report": report}
