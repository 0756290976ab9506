"""Anatomy-aware colonic lumen: which gas is colon, which bright voxels are colonic content.

A CT colonography volume holds gas in many places (outside the body, lungs, stomach, small
bowel, the insufflated colon, dark metal streaks) and bright voxels in many more (bone, metal,
calcifications, contrast in the bladder, kidneys and vessels, tagged fluid and stool in the
colon). Electronic cleansing may turn bright voxels into air only where they are colonic
content. :func:`lumen_segmentation` decides this from connectivity:

1. **Outside air** is the non-body region (``hu <= body_hu``) connected, slice by slice, to the
   (y, x) border of the slice (it includes the table's foam core and the padding outside a
   truncated field of view, -2000 or -3024 HU).
2. The remaining gas (``hu < air_hu``) is split into 6-connected components. Components under
   ``min_volume_mm3`` are noise pockets ("small"); components whose median HU is above
   ``lung_hu`` are "lungs" (aerated lung reads -900..-800 HU, colonic gas about -1000) when at
   least ``lung_min_mm3`` (2 ml), "small" otherwise (a thin channel, partial volume); gas
   lying mostly within ``streak_mm`` of metal (``hu > metal_hu``) is "bone/metal" (dark streaks
   of photon starvation read as air next to a prosthesis).
3. **Content.** Tagged voxels (``tagged_hu < hu <= max_content_hu``, opened with the
   6-neighbour cross) are split into 26-connected components. A component is content of a gas
   component when it comes within ``contact_mm`` of it: tagged fluid lies under its gas with
   a flat level, tagged stool touches the gas. Bone, metal, bladder or vascular contrast never
   touch intestinal gas, so they are never content.
4. **Pieces.** Gas components joined through shared content form one piece (a segment filled
   with tagged fluid between two gas pockets is one colon). The largest piece is colon; pieces
   smaller than ``min_fraction`` of it are dropped ("small bowel": CT cannot tell a small
   bowel loop, a gastric bubble and a cut-off colon segment of that size apart); when lungs are
   present, a further piece within ``stomach_mm`` (along z) of the lung bases and under half
   the colon's volume is dropped as "stomach".

What CT does not allow: a small-bowel loop or a stomach as large as the colon and not near the
lungs is kept; a colon segment cut off by a collapse and smaller than ``min_fraction`` of the
rest is lost; bone or bladder contrast separated from tagged colonic fluid by less than the
blur (about 2 mm of tissue) joins the fluid's component and is cleansed with it, except voxels
above ``max_content_hu``, which are never changed.

The result is reported per gas component (volume, centroid, reason) so every run says what it
took as colon (:func:`lumen_summary`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from .morphology import bounding_box, box_max, dilate_cross, erode_cross
from .surface import _check_triple, _check_volume

__all__ = [
    "MAX_CONTENT_HU",
    "METAL_HU",
    "DROP_REASONS",
    "NoColonicGasError",
    "outside_mask",
    "tagged_mask",
    "lumen_segmentation",
    "colonic_lumen",
    "check_colonic_gas",
    "join_cleansed_content",
    "GasComponents",
    "gas_components",
    "classify_gas",
    "content_labels",
    "content_pairs",
    "contact_reach",
    "keep_pieces",
    "lumen_report",
    "lumen_summary",
    "mask_to_runs",
    "runs_to_mask",
    "fill_runs",
]

#: Tagged colonic content is at most this bright; brighter voxels (dense cortex, metal) are never
#: changed by cleansing. Barium/iodine tagging reads 300-1100 HU (AMC phantom) and rarely more.
MAX_CONTENT_HU = 2000.0
#: Metal (prostheses, screws): at or above the top of the 12-bit scale, 3071 HU, on most scanners.
METAL_HU = 2500.0
#: The reasons a gas component can be dropped for, in the order the summary lists them.
DROP_REASONS = ("lungs", "outside air", "stomach", "small bowel", "bone/metal", "small")


class NoColonicGasError(ValueError):
    """The volume has no gas that can be an insufflated colon."""


def _in_slice_structure():
    s = np.zeros((3, 3, 3), dtype=bool)
    s[1] = ndimage.generate_binary_structure(2, 1)
    return s


def outside_mask(hu, *, body_hu=-300.0):
    """Non-body voxels connected, within their axial slice, to the slice's (y, x) border.

    A slice-wise test, not a 3-D one: in a crop the colon leaves through the first and last
    slices and would otherwise join "outside". Padding outside a truncated field of view
    (-2000 or -3024 HU) and the table's foam core are outside too.

    Parameters
    ----------
    hu : (Z, Y, X) array
        CT in HU.

    Returns
    -------
    outside : (Z, Y, X) bool
    """
    hu = _check_volume(hu)
    lab, n = ndimage.label(hu <= body_hu, structure=_in_slice_structure())
    border = np.zeros(n + 1, dtype=bool)
    for face in (lab[:, 0, :], lab[:, -1, :], lab[:, :, 0], lab[:, :, -1]):
        border[np.unique(face)] = True
    border[0] = False
    return border[lab]


def tagged_mask(hu, *, tagged_hu=200.0):
    """Tagged-looking voxels: ``hu > tagged_hu`` opened with the 6-neighbour cross.

    The opening keeps single bright noise voxels and layers thinner than 3 voxels out. Outside
    the volume counts as tagged for the erosion, so a pool cut by the border is not eroded from
    that side. Local: depends on the input within 2 voxels.
    """
    hu = _check_volume(hu)
    t = hu > tagged_hu
    if not t.any():
        return t
    return dilate_cross(erode_cross(t, border_value=True))


def _fmt_ml(ml):
    if ml >= 1000.0:
        return f"{ml / 1000.0:.3g} l"
    if ml >= 1.0:
        return f"{ml:.0f} ml"
    return f"{ml:.2g} ml"


def lumen_summary(report):
    """One line for a lumen report, e.g. ``lumen: 1 piece, 1.21 l; dropped: lungs 3.1 l, ...``."""
    kept = report.get("kept", [])
    total = sum(k["volume_ml"] for k in kept)
    head = f"lumen: {len(kept)} piece{'s' if len(kept) != 1 else ''}, {_fmt_ml(total)}"
    parts = []
    for reason in DROP_REASONS:
        items = [d for d in report.get("dropped", []) if d["reason"] == reason]
        if not items:
            continue
        n = sum(int(d.get("count", 1)) for d in items)
        vol = sum(d["volume_ml"] for d in items)
        if reason == "outside air":
            parts.append("outside air")
        elif reason == "lungs":
            parts.append(f"lungs {_fmt_ml(vol)}")
        else:
            parts.append(f"{n} pocket{'s' if n != 1 else ''} {_fmt_ml(vol)} ({reason})")
    return head + ("; dropped: " + ", ".join(parts) if parts else "")


@dataclass
class GasComponents:
    """Per-component statistics of the gas components 1..n (row 0, the background, unused).

    Everything the keep/drop rules read, so the same rules run on the whole volume
    (:func:`lumen_segmentation`) and on statistics merged from z-slabs
    (:mod:`ctc_cad.tasks.lumenblocks`).

    Attributes
    ----------
    counts : (n + 1,) int64
        Voxels per component.
    zmin, zmax : (n + 1,) int64
        First and last slice of each component.
    coord_sums : (n + 1, 3) float64
        Sums of the voxel indices (z, y, x); integers below 2**53, so exact in any order.
    n_outside_air : int
        Voxels of outside air (``hu < air_hu`` and :func:`outside_mask`).
    """

    counts: np.ndarray
    zmin: np.ndarray
    zmax: np.ndarray
    coord_sums: np.ndarray
    n_outside_air: int


def _check_segmentation_args(spacing, origin, air_hu, body_hu, tagged_hu, max_content_hu, min_fraction):
    sp = _check_triple(spacing, "spacing", positive=True)
    org = _check_triple(origin, "origin")
    if not air_hu < body_hu:
        raise ValueError(f"air_hu ({air_hu}) must be below body_hu ({body_hu})")
    if tagged_hu is not None and not tagged_hu < max_content_hu:
        raise ValueError(f"tagged_hu ({tagged_hu}) must be below max_content_hu ({max_content_hu})")
    if not 0.0 <= min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in [0, 1], got {min_fraction!r}")
    return sp, org


def gas_components(labels: np.ndarray, n: int, *, n_outside_air: int, z0: int = 0) -> GasComponents:
    """:class:`GasComponents` of a labelled gas volume (or a z-slab of one starting at ``z0``).

    Parameters
    ----------
    labels : (Z, Y, X) int
        Component labels 1..n, 0 elsewhere.
    """
    lab = np.ascontiguousarray(labels)
    if lab.ndim != 3 or lab.dtype.kind not in "iu":
        raise ValueError(f"labels must be a 3-D integer array, got {lab.dtype} {lab.shape}")
    counts, zmin, zmax, sums = _gas_stats(lab, int(n), int(z0))
    return GasComponents(counts, zmin, zmax, sums, int(n_outside_air))


# one pass over the labels instead of bincount + find_objects + three weighted bincounts
# (5x faster on a 64-slice slab); the coordinate sums are integers, so exact in any order
@njit(cache=True, nogil=True)
def _gas_stats(labels, n, z0):
    counts = np.zeros(n + 1, np.int64)
    zmin = np.full(n + 1, np.iinfo(np.int64).max, np.int64)
    zmax = np.zeros(n + 1, np.int64)
    sums = np.zeros((n + 1, 3), np.float64)
    n_z, n_y, n_x = labels.shape
    for z in range(n_z):
        for y in range(n_y):
            for x in range(n_x):
                i = labels[z, y, x]
                counts[i] += 1
                if i == 0:
                    continue
                zmin[i] = min(zmin[i], z0 + z)
                zmax[i] = max(zmax[i], z0 + z)
                sums[i, 0] += z0 + z
                sums[i, 1] += y
                sums[i, 2] += x
    for i in range(n + 1):
        if i == 0 or counts[i] == 0:
            zmin[i] = 0
            zmax[i] = 0
    return counts, zmin, zmax, sums


def classify_gas(
    gas: GasComponents, *, vox_mm3, min_volume_mm3, near_metal, median_of, lung_hu, lung_min_mm3
):
    """Steps 2 of the rule (module doc): "small", "bone/metal" and "lungs" per component.

    Parameters
    ----------
    near_metal : (n + 1,) int or None
        Voxels of each component within ``streak_mm`` of metal; None when there is no metal.
    median_of : callable
        ``median_of(i)`` -> the median HU of component i (asked only for the big ones).

    Returns
    -------
    reason : (n + 1,) object
        '' for a candidate, a :data:`DROP_REASONS` entry otherwise ('-' for the background).
    cand : (C,) int64
        The candidate components, increasing.
    """
    counts = gas.counts
    n = len(counts) - 1
    reason = np.array([""] * (n + 1), dtype=object)
    reason[0] = "-"
    small = counts * vox_mm3 < min_volume_mm3
    small[0] = False
    reason[small] = "small"
    big = [i for i in range(1, n + 1) if not small[i]]
    # metal first: dark streaks read between lung and gas, and must not be called lungs
    if near_metal is not None:
        frac = near_metal / np.maximum(counts, 1)
        for i in np.flatnonzero(frac >= 0.5):
            if i > 0 and reason[i] == "":
                reason[i] = "bone/metal"
    if lung_hu is not None:
        for i in big:
            if reason[i] == "" and median_of(i) > lung_hu:
                # lung-like HU in a small component: a thin channel or a partial-volume pocket
                reason[i] = "lungs" if counts[i] * vox_mm3 >= lung_min_mm3 else "small"
    return reason, np.array([i for i in big if reason[i] == ""], dtype=np.int64)


def contact_reach(spacing, contact_mm) -> np.ndarray:
    """Voxels per axis (1..3) within which tagged content touches gas."""
    return np.clip(np.rint(contact_mm / np.asarray(spacing, dtype=np.float64)), 1, 3).astype(int)


def content_pairs(gas_labels, t_lab, cand, reach) -> np.ndarray:
    """(P, 2) unique rows (content label, gas label): at every content voxel, the largest
    candidate gas label within ``reach`` voxels (a box) of it.

    The label arrays may be a box of the volume provided it holds every candidate voxel
    within ``reach`` of its content voxels (outside the box counts as no gas).
    """
    lut = np.zeros(int(gas_labels.max(initial=0)) + 1, dtype=gas_labels.dtype)
    c = cand[cand < len(lut)]
    lut[c] = c
    near_gas = box_max(lut[gas_labels], reach)
    both = (t_lab > 0) & (near_gas > 0)
    return np.unique(np.stack([t_lab[both], near_gas[both]], axis=1), axis=0).reshape(-1, 2)


def _pieces(gas: GasComponents, cand, pairs, t_counts, sp, org):
    """Gas components joined through shared content (bipartite graph gas <-> content)."""
    counts = gas.counts
    g_nodes = len(counts)
    n_t = len(t_counts) - 1
    rows = pairs[:, 1].astype(np.int64)
    cols = g_nodes + pairs[:, 0].astype(np.int64)
    graph = sparse.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(g_nodes + n_t + 1,) * 2)
    _, comp = csgraph.connected_components(graph, directed=False)
    piece_of_gas = comp[:g_nodes]
    content_of = {int(t): int(g) for t, g in pairs}  # content component -> one gas component
    pieces: dict = {}
    for i in cand:
        pieces.setdefault(int(piece_of_gas[i]), {"gas": [], "content": []})["gas"].append(int(i))
    for t, g in content_of.items():
        pieces[int(piece_of_gas[g])]["content"].append(t)
    for p in pieces.values():
        p["gas_vox"] = int(counts[p["gas"]].sum())
        p["content_vox"] = int(t_counts[p["content"]].sum()) if p["content"] else 0
        p["vox"] = p["gas_vox"] + p["content_vox"]
        z = np.concatenate([_z_extent(gas, i, sp, org) for i in p["gas"]])
        p["z_range"] = (float(z.min()), float(z.max()))
    return pieces


def keep_pieces(gas: GasComponents, reason, cand, pairs, t_counts, *, sp, org, min_fraction, stomach_mm):
    """Steps 4 of the rule: pieces, the largest is colon, "stomach" and "small bowel" dropped.

    ``reason`` is updated in place. Returns the kept pieces (dicts with ``gas`` and
    ``content`` labels and voxel counts) and the keep flags per gas and content label.
    """
    pieces = _pieces(gas, cand, pairs, t_counts, sp, org)
    lungs = [i for i in range(1, len(gas.counts)) if reason[i] == "lungs"]
    lung_z = np.concatenate([_z_extent(gas, i, sp, org) for i in lungs]) if lungs else None
    kept = []
    if pieces:
        largest = max(pieces, key=lambda k: pieces[k]["vox"])
        big_vox = pieces[largest]["vox"]
        for key, p in pieces.items():
            why = ""
            # position first (the more specific reason), then size
            if key != largest and stomach_mm is not None and lung_z is not None and p["vox"] < 0.5 * big_vox:
                gap = max(lung_z.min() - p["z_range"][1], p["z_range"][0] - lung_z.max(), 0.0)
                if gap < stomach_mm:
                    why = "stomach"
            if not why and key != largest and p["vox"] < min_fraction * big_vox:
                why = "small bowel"
            if why:
                reason[p["gas"]] = why
            else:
                kept.append(p)
    keep_gas = np.zeros(len(gas.counts), dtype=bool)
    keep_t = np.zeros(len(t_counts), dtype=bool)
    for p in kept:
        keep_gas[p["gas"]] = True
        keep_t[p["content"]] = True
    return kept, keep_gas, keep_t


def lumen_report(gas: GasComponents, reason, kept, *, sp, org) -> dict:
    """The JSON-able record of every gas component.

    ``kept``: one entry per piece (``volume_ml``, ``gas_ml``, ``content_ml``, ``voxels``,
    ``centroid_mm``); ``dropped``: one entry per gas component with ``reason`` in
    :data:`DROP_REASONS`, ``volume_ml``, ``voxels``, ``centroid_mm`` (components under
    ``min_volume_mm3`` summed in one entry with ``count``); ``summary`` (:func:`lumen_summary`).
    """
    vox_mm3 = float(np.prod(sp))
    counts = gas.counts
    n = len(counts) - 1
    cents = gas.coord_sums[1:] / np.maximum(counts[1:], 1)[:, None]
    cents = org + cents * sp

    def entry(vox, c):
        return {
            "volume_ml": round(vox * vox_mm3 / 1000.0, 3),
            "voxels": int(vox),
            "centroid_mm": [round(float(v), 2) for v in c],
        }

    kept_rows = []
    for p in sorted(kept, key=lambda p: -p["vox"]):
        w = counts[p["gas"]].astype(np.float64)
        c = (cents[np.asarray(p["gas"]) - 1] * w[:, None]).sum(axis=0) / w.sum()
        row = entry(p["vox"], c)
        row["gas_ml"] = round(p["gas_vox"] * vox_mm3 / 1000.0, 3)
        row["content_ml"] = round(p["content_vox"] * vox_mm3 / 1000.0, 3)
        kept_rows.append(row)
    dropped: list[dict] = []
    if gas.n_outside_air:
        dropped.append({"reason": "outside air", "volume_ml": round(gas.n_outside_air * vox_mm3 / 1000.0, 3)})
    for i in range(1, n + 1):
        if reason[i] not in ("", "small"):
            dropped.append({"reason": str(reason[i]), **entry(counts[i], cents[i - 1])})
    small = reason == "small"
    if small.any():
        dropped.append(
            {
                "reason": "small",
                "count": int(small.sum()),
                "volume_ml": round(float(counts[small].sum()) * vox_mm3 / 1000.0, 3),
                "voxels": int(counts[small].sum()),
            }
        )
    report: dict = {"kept": kept_rows, "dropped": dropped}
    report["summary"] = lumen_summary(report)
    return report


def content_labels(hu, *, tagged_hu, max_content_hu):
    """26-connected components of the tagged-looking voxels at most ``max_content_hu``."""
    t_open = tagged_mask(hu, tagged_hu=tagged_hu)
    return ndimage.label(t_open & (hu <= max_content_hu), structure=np.ones((3, 3, 3), bool))


def lumen_segmentation(
    hu,
    *,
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
):
    """Colonic gas, colonic tagged content and a record of every gas component (module doc).

    Parameters
    ----------
    hu : (Z, Y, X) array
        CT in HU (uncleansed).
    spacing, origin : 3 floats
        Voxel spacing and position of voxel (0, 0, 0), mm, (z, y, x).
    tagged_hu : float or None
        Content threshold; ``None`` takes no content (for a CT that is already cleansed).
    lung_hu : float or None
        Median-HU limit for lungs; ``None`` keeps lung-like gas.
    Other parameters: thresholds in HU, sizes in mm or mm³, as in the module doc.

    Returns
    -------
    dict
        ``gas`` (Z, Y, X) bool, the kept gas; ``colonic_tagged`` (Z, Y, X) bool, the tagged
        voxels that are colonic content (pass to :func:`ctc_cad.tasks.surface.cleanse_tagged`);
        ``outside`` (Z, Y, X) bool; ``report``: the JSON-able record of :func:`lumen_report`.
    """
    hu = _check_volume(hu)
    sp, org = _check_segmentation_args(
        spacing, origin, air_hu, body_hu, tagged_hu, max_content_hu, min_fraction
    )
    outside = outside_mask(hu, body_hu=body_hu)
    air = hu < air_hu
    n_out_air = int(np.count_nonzero(air & outside))
    labels, n = ndimage.label(air & ~outside)
    del air
    gas = gas_components(labels, n, n_outside_air=n_out_air)
    boxes = ndimage.find_objects(labels)
    metal = hu > metal_hu
    near = _near_metal_counts(labels, n, metal, sp, streak_mm) if metal.any() else None
    del metal

    def median_of(i):
        box = boxes[i - 1]
        return np.median(hu[box][labels[box] == i])

    reason, cand = classify_gas(
        gas,
        vox_mm3=float(np.prod(sp)),
        min_volume_mm3=min_volume_mm3,
        near_metal=near,
        median_of=median_of,
        lung_hu=lung_hu,
        lung_min_mm3=lung_min_mm3,
    )
    t_lab, t_counts, pairs = None, np.zeros(1, np.int64), np.zeros((0, 2), np.int64)
    if tagged_hu is not None and len(cand):
        t_lab, n_t = content_labels(hu, tagged_hu=tagged_hu, max_content_hu=max_content_hu)
        t_counts = np.bincount(t_lab.ravel(), minlength=n_t + 1)
        box = _candidate_box(boxes, cand, contact_reach(sp, contact_mm), hu.shape)
        pairs = content_pairs(labels[box], t_lab[box], cand, contact_reach(sp, contact_mm))
    kept, keep_gas, keep_t = keep_pieces(
        gas, reason, cand, pairs, t_counts, sp=sp, org=org, min_fraction=min_fraction, stomach_mm=stomach_mm
    )
    colonic = keep_t[t_lab] if t_lab is not None else np.zeros(hu.shape, dtype=bool)
    report = lumen_report(gas, reason, kept, sp=sp, org=org)
    return {"gas": keep_gas[labels], "colonic_tagged": colonic, "outside": outside, "report": report}


def _candidate_box(boxes, cand, reach, shape):
    # only within the candidates' bounding box (plus the reach): not the table, outside, lungs
    lo = np.min([[s.start for s in boxes[i - 1]] for i in cand], axis=0) - reach
    hi = np.max([[s.stop for s in boxes[i - 1]] for i in cand], axis=0) + reach
    return tuple(slice(int(a), int(b)) for a, b in zip(np.maximum(lo, 0), np.minimum(hi, shape), strict=True))


def _z_extent(gas: GasComponents, i, sp, org):
    return org[0] + sp[0] * np.array([gas.zmin[i], gas.zmax[i]], dtype=np.float64)


def _near_metal_counts(labels, n, metal, sp, streak_mm, *, core=None):
    """Voxels of each gas component (labels 1..n) within ``streak_mm`` of a ``metal`` voxel.

    ``core`` (a z slice) restricts the count to those slices of ``labels`` and ``metal`` (a
    slab with the metal around it); the distance still sees all of ``metal``.
    """
    idx = np.argwhere(metal)
    pad = np.ceil(streak_mm / sp).astype(int)
    lo = np.maximum(idx.min(axis=0) - pad, 0)
    hi = np.minimum(idx.max(axis=0) + pad + 1, labels.shape)
    if core is not None:  # the distance box need not reach past the core's own pad
        lo[0] = max(lo[0], core.start - pad[0])
        hi[0] = min(hi[0], core.stop + pad[0])
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    if any(b.start >= b.stop for b in box):
        return np.zeros(n + 1, np.int64)
    dist = ndimage.distance_transform_edt(~metal[box], sampling=sp)
    lab = labels[box]
    near = (dist <= streak_mm) & (lab > 0)
    if core is not None:
        keep = np.zeros(lab.shape[0], bool)
        keep[max(core.start - box[0].start, 0) : max(core.stop - box[0].start, 0)] = True
        near &= keep[:, None, None]
    return np.bincount(lab[near], minlength=n + 1)


def mask_to_runs(mask):
    """Run-length code of a bool volume along x: (R, 4) int32 rows ``z, y, x0, x1`` (x1 exclusive).

    Compact for masks made of blobs (a colonic-content mask of a paper-scale scan is a few
    hundred kB), and a region can be decoded without the whole volume (:func:`runs_to_mask`).
    """
    m = np.asarray(mask)
    if m.ndim != 3 or m.dtype != bool:
        raise ValueError(f"mask must be a 3-D bool array, got {m.dtype} {m.shape}")
    pad = np.zeros(m.shape[:2] + (m.shape[2] + 2,), dtype=np.int8)
    pad[:, :, 1:-1] = m
    d = np.diff(pad, axis=2)
    zs, ys, x0 = np.nonzero(d == 1)
    _, _, x1 = np.nonzero(d == -1)  # same (z, y) row order as the starts
    return np.stack([zs, ys, x0, x1], axis=1).astype(np.int32)


def runs_to_mask(runs, lo, hi):
    """The box ``[lo, hi)`` (voxel indices, z, y, x) of a volume coded by :func:`mask_to_runs`.

    Returns
    -------
    mask : (hi - lo) bool
    """
    r = np.asarray(runs).reshape(-1, 4).astype(np.int64)
    lo = np.asarray(lo, dtype=np.int64)
    hi = np.asarray(hi, dtype=np.int64)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi < lo):
        raise ValueError(f"lo and hi must be 3 indices with lo <= hi, got {lo!r}, {hi!r}")
    shape = tuple(int(v) for v in hi - lo)
    sel = (r[:, 0] >= lo[0]) & (r[:, 0] < hi[0]) & (r[:, 1] >= lo[1]) & (r[:, 1] < hi[1])
    r = r[sel]
    x0 = np.clip(r[:, 2] - lo[2], 0, shape[2])
    x1 = np.clip(r[:, 3] - lo[2], 0, shape[2])
    ok = x1 > x0
    r, x0, x1 = r[ok], x0[ok], x1[ok]
    out = np.zeros(shape, dtype=bool)
    if len(r) and out.size:
        rows = (r[:, 0] - lo[0]) * shape[1] + (r[:, 1] - lo[1])
        _set_runs(out.reshape(-1, shape[2]), rows, x0, x1)
    return out


def fill_runs(shape, zz, yy, x0, x1, values, dtype) -> np.ndarray:
    """A ``shape`` array of ``dtype``, ``values`` added over each run ``[x0, x1)`` of row
    (zz, yy), 0 elsewhere. Works on the rows that have runs only (a difference array and a
    cumulative sum per row), so decoding a slab of a sparse mask is cheap."""
    out = np.zeros(shape, dtype=dtype)
    if len(zz) == 0 or out.size == 0:
        return out
    rows = np.asarray(zz, np.int64) * shape[1] + np.asarray(yy, np.int64)
    v = np.asarray(values, dtype=dtype)
    _add_runs(out.reshape(-1, shape[2]), rows, np.asarray(x0, np.int64), np.asarray(x1, np.int64), v)
    return out


# plain loops over the runs (numba): a slab of outside air has ~70 000 runs, and the
# difference-array form (np.unique + np.add.at + cumsum) took 10x longer
@njit(cache=True, nogil=True)
def _add_runs(out, rows, x0, x1, values):
    for i in range(len(rows)):
        for x in range(x0[i], x1[i]):
            out[rows[i], x] += values[i]


@njit(cache=True, nogil=True)
def _set_runs(out, rows, x0, x1):
    for i in range(len(rows)):
        out[rows[i], x0[i] : x1[i]] = True


def check_colonic_gas(report: dict) -> None:
    """Raise :class:`NoColonicGasError` when a lumen report keeps no piece."""
    if not report["kept"]:
        dropped = report["summary"].partition("; dropped: ")[2] or "no gas inside the body"
        raise NoColonicGasError(
            f"no colonic gas found (dropped: {dropped}); CT colonography needs an insufflated colon"
        )


def colonic_lumen(hu, *, spacing, origin=(0.0, 0.0, 0.0), rim_mm=1.5, **options):
    """Cleansed CT and lumen mask of an uncleansed CT, with the lumen report.

    :func:`lumen_segmentation`, then :func:`ctc_cad.tasks.surface.cleanse_tagged` of the colonic
    content only; the lumen is the kept gas plus the cleansed content that became air.

    Parameters
    ----------
    hu : (Z, Y, X) array
        CT in HU.
    spacing, origin : 3 floats
        mm, (z, y, x).
    rim_mm : float
        Cleansing rim (:func:`ctc_cad.tasks.surface.cleanse_tagged`).
    **options
        Passed to :func:`lumen_segmentation`.

    Returns
    -------
    dict
        ``clean`` (Z, Y, X) float32, ``lumen`` (Z, Y, X) bool, ``colonic_tagged`` (Z, Y, X) bool,
        ``report`` (JSON-able, see :func:`lumen_segmentation`).

    Raises
    ------
    NoColonicGasError
        When no gas component can be colon (a gas-free crop, a volume of lungs and bone only).
    """
    from .surface import cleanse_tagged

    seg = lumen_segmentation(hu, spacing=spacing, origin=origin, **options)
    rep = seg["report"]
    check_colonic_gas(rep)
    keys = ("tagged_hu", "air_hu", "max_content_hu")
    kw = {k: options[k] for k in keys if k in options and options[k] is not None}
    colonic = seg["colonic_tagged"]
    clean = cleanse_tagged(hu, spacing=spacing, colonic=colonic, rim_mm=rim_mm, **kw)
    lumen = seg["gas"].copy()
    air_hu = options.get("air_hu", -700.0)
    join_cleansed_content(
        lumen, colonic, clean, lambda zs: seg["outside"][zs], spacing=spacing, rim_mm=rim_mm, air_hu=air_hu
    )
    return {"clean": clean, "lumen": lumen, "colonic_tagged": colonic, "report": rep}


def join_cleansed_content(lumen, colonic, clean, outside_of, *, spacing, rim_mm=1.5, air_hu=-700.0):
    """Add to ``lumen`` (in place) the cleansed content that became air: voxels within the
    cleansing rim of ``colonic`` below ``air_hu`` in ``clean`` and not outside air.

    Local (the rim, at most 2 voxels), so a z-slab with that halo gets the whole volume's
    answer. ``outside_of(z_slice)`` returns :func:`outside_mask` of those slices (whole (y, x)
    planes): the whole volume's mask, or the slab's own (it is slice by slice).
    """
    from .surface import _ellipsoid, _rim_voxels

    if not colonic.any():
        return
    # only near the content: the box of the colonic voxels grown by the rim
    r = _rim_voxels(spacing, rim_mm)
    first, last = bounding_box(colonic)  # type: ignore[misc]  # colonic.any() above
    lo = np.maximum(first - r - 1, 0)
    hi = np.minimum(last + r + 2, colonic.shape)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    zone = ndimage.binary_dilation(colonic[box], structure=_ellipsoid(r))
    lumen[box] |= zone & (clean[box] < air_hu) & ~outside_of(box[0])[:, box[1], box[2]]
