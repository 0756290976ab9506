"""Candidates against ground truth: matching, cohort sensitivity and false positives (paper §3.2).

Conventions (docs/methods.md, "Reporting conventions"):

- a polyp counts once per patient and is *found* if at least one true-positive candidate hits it
  in either of the patient's datasets (supine or prone);
- false positives are counted per dataset (one series: the paper's Fig. 8) and per patient (the
  sum over the patient's series);
- size classes by diameter: small 1–5 mm, medium 6–9, large 10–19, mass ≥ 20 (half-open
  intervals on the real diameter: [0, 6), [6, 10), [10, 20), [20, ∞)).

A candidate table is a dict of equal-length 1-D arrays with at least ``n_vertices`` and either
``polyp_id`` ('' for a false positive) or the centroid ``z``, ``y``, ``x`` in mm (then it is
matched here). No pandas: everything is plain dicts of numpy arrays and lists; ``*_to_rows``
give rows for a CSV writer and :func:`jsonable` gives what ``json.dump`` takes.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping

import numpy as np

from .types import CohortMetrics, SizeClassMetrics

__all__ = [
    "SIZE_CLASSES",
    "FP_CATEGORIES",
    "size_class",
    "match_candidates",
    "cohort_metrics",
    "method_metrics",
    "operating_point",
    "common_target_sensitivity",
    "operating_thresholds",
    "fp_at_matched_sensitivity",
    "fp_sources",
    "count_fp_sources",
    "fp_source_of",
    "metrics_to_rows",
    "jsonable",
]

# name, lower bound (inclusive), upper bound (exclusive), in mm of diameter
SIZE_CLASSES = (
    ("small", 0.0, 6.0),
    ("medium", 6.0, 10.0),
    ("large", 10.0, 20.0),
    ("mass", 20.0, math.inf),
)

FP_CATEGORIES = ("polyp-adjacent", "bone-metal", "extracolonic", "stool", "fluid", "fold", "wall", "other")

# Structure labels of the synthetic volumes (docs/internal-api.md) grouped by FP category, in
# priority order. Bone/metal (11 bone, 12 metal, 18 calcification) and extracolonic (13 bladder,
# 14 table, 16 stomach gas, 17 small-bowel gas) come first: a candidate there means the wall
# surface itself is wrong (segmentation), whatever colonic structure is also near.
_LABEL_GROUPS = {
    "polyp-adjacent": (5,),
    "bone-metal": (11, 12, 18),
    "extracolonic": (13, 14, 16, 17),
    "stool": (6,),
    "fluid": (7, 8),
    "fold": (4,),
    "wall": (1, 2, 3),
}
_AIR_LABELS = (0, 9, 10, 15)

DEFAULT_MARGIN_MM = 3.0


def size_class(diameter_mm):
    """Size class name of a polyp diameter in mm ('small', 'medium', 'large' or 'mass')."""
    d = float(diameter_mm)
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"polyp diameter must be a positive number of mm, got {diameter_mm!r}")
    for name, lo, hi in SIZE_CLASSES:
        if lo <= d < hi:
            return name
    raise AssertionError("unreachable")  # the classes cover (0, inf)


def _polyp_arrays(polyps):
    ids, centres, diameters = [], [], []
    for k, p in enumerate(polyps):
        try:
            ids.append(str(p["polyp_id"]))
            centres.append(np.asarray(p["centre_mm"], dtype=np.float64))
            diameters.append(float(p["diameter_mm"]))
        except KeyError as e:
            raise ValueError(f"polyp {k} has no {e.args[0]!r} key") from None
        if centres[-1].shape != (3,):
            raise ValueError(f"polyp {ids[-1]!r}: centre_mm must be (z, y, x), got {centres[-1]}")
        if not diameters[-1] > 0:
            raise ValueError(f"polyp {ids[-1]!r}: diameter_mm must be positive")
        if ids[-1] == "":
            raise ValueError(f"polyp {k}: polyp_id must not be empty ('' marks a false positive)")
    if len(set(ids)) != len(ids):
        raise ValueError(f"polyp ids are not unique: {ids}")
    return ids, np.reshape(centres, (-1, 3)), np.asarray(diameters, dtype=np.float64)


def _as_zyx(cand_zyx):
    c = np.asarray(cand_zyx, dtype=np.float64)
    if c.ndim == 1 and c.size == 0:
        c = c.reshape(0, 3)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"candidate centroids must have shape (C, 3), got {c.shape}")
    return c


def match_candidates(cand_zyx, polyps, *, margin_mm=DEFAULT_MARGIN_MM):
    """Ground-truth polyp hit by each candidate, '' for a false positive.

    Rule: candidate c is a true positive for polyp p when
    ``‖c − centre_p‖ ≤ diameter_p / 2 + margin_mm``; when several polyps qualify, the one with
    the nearest centre wins. A candidate's centroid lies on the polyp's surface, about a radius
    from its centre (a little less for a cap cluster, more for a pedunculated head seen from
    the side), hence the radius plus a margin.

    Parameters
    ----------
    cand_zyx : (C, 3) array_like of float
        Candidate centroids in mm, (z, y, x).
    polyps : sequence of dict
        Ground truth of the dataset; each with ``polyp_id`` (non-empty str), ``centre_mm``
        (z, y, x) and ``diameter_mm``.
    margin_mm : float, keyword-only
        Tolerance added to the radius (default 3 mm).

    Returns
    -------
    polyp_id : (C,) ndarray of str
        The matched polyp's id, '' where no polyp qualifies.

    Examples
    --------
    >>> gt = [{"polyp_id": "p1", "centre_mm": (10, 10, 10), "diameter_mm": 8}]
    >>> match_candidates([[10, 10, 15], [10, 10, 18]], gt).tolist()
    ['p1', '']
    """
    c = _as_zyx(cand_zyx)
    if not (np.isfinite(margin_mm) and margin_mm >= 0):
        raise ValueError(f"margin_mm must be a non-negative number, got {margin_mm}")
    ids, centres, diameters = _polyp_arrays(polyps)
    width = max([len(i) for i in ids], default=1)
    out = np.full(len(c), "", dtype=f"<U{width}")
    if not ids or not len(c):
        return out
    d = np.linalg.norm(c[:, None, :] - centres[None, :, :], axis=2)  # (C, P)
    d = np.where(d <= diameters[None, :] / 2 + margin_mm, d, np.inf)
    best = np.argmin(d, axis=1)
    hit = np.isfinite(d[np.arange(len(c)), best])
    out[hit] = np.asarray(ids)[best[hit]]
    return out


def _polyp_ids_of(table, gt, *, margin_mm, dataset_id):
    if "n_vertices" not in table:
        raise ValueError(f"candidate table of {dataset_id!r} has no 'n_vertices' column")
    n = np.asarray(table["n_vertices"]).astype(np.int64).reshape(-1)
    if "polyp_id" in table:
        pid = np.asarray(table["polyp_id"]).astype(str).reshape(-1)
    elif all(k in table for k in ("z", "y", "x")):
        zyx = np.stack([np.asarray(table[k], dtype=np.float64).reshape(-1) for k in "zyx"], 1)
        pid = match_candidates(zyx, gt.get("polyps", []), margin_mm=margin_mm)
    else:
        raise ValueError(f"candidate table of {dataset_id!r} has neither 'polyp_id' nor z, y, x")
    if pid.shape != n.shape:
        raise ValueError(f"candidate table of {dataset_id!r}: columns have different lengths")
    return n, pid


def cohort_metrics(
    candidate_tables,
    ground_truths,
    *,
    n_range=range(9, 17),
    margin_mm=DEFAULT_MARGIN_MM,
):
    """Per-polyp sensitivity and false positives of one method against the N threshold.

    Parameters
    ----------
    candidate_tables : mapping of dataset_id -> dict of (C,) arrays
        One table per dataset with ``n_vertices`` and ``polyp_id`` ('' = false positive), or
        with centroids ``z``, ``y``, ``x`` (then matched with :func:`match_candidates`).
        Candidates must have been found with ``min_vertices`` ≤ min(n_range).
    ground_truths : mapping of dataset_id -> dict
        ``{"patient_id": str, "position": str, "polyps": [dict(polyp_id, centre_mm,
        diameter_mm), ...]}``. A polyp is identified across a patient's datasets by its
        ``polyp_id``; its size class is its ``size_class`` if that names a class of
        :data:`SIZE_CLASSES`, else :func:`size_class` of its diameter. Both mappings must
        have the same keys.
    n_range : iterable of int, keyword-only
        Thresholds N: a candidate is kept when it has at least N vertices (paper: 9..16).
    margin_mm : float, keyword-only
        Passed to :func:`match_candidates` for tables without ``polyp_id``.

    Returns
    -------
    metrics : dict
        The JSON-facing form (summary.json's ``methods`` entries) of :func:`method_metrics`'s
        :class:`~ctc_cad.tasks.types.CohortMetrics`; with L = len(n_range):

        - ``n`` : (L,) int, the thresholds;
        - ``n_datasets``, ``n_patients``, ``total`` (polyps, once per patient) : int;
        - ``found`` : (L,) int and ``sensitivity`` : (L,) float (NaN if there are no polyps);
        - ``by_size`` : {class: {"total": int, "found": (L,) int, "sensitivity": (L,) float}}
          for every class in :data:`SIZE_CLASSES`;
        - ``fp_total`` : (L,) int, false positives over all datasets;
        - ``fp_per_dataset`` : (L,) float, mean over datasets;
        - ``fp_per_patient`` : (L,) float, a patient's datasets summed, mean over patients;
        - ``tp_candidates`` : (L,) int, kept candidates that hit a polyp (several may hit the
          same polyp; they are neither extra finds nor false positives);
        - ``missed`` : list of L lists of "patient_id/polyp_id" strings;
        - ``best_n`` : {"patient_id/polyp_id": {position: int}}, the largest cluster that
          hits the polyp in each of the patient's datasets (0: not hit), keyed by the
          dataset's ``position`` (its id if the position is missing or repeated). The polyp is
          found for N ≤ the largest of these, which is how the paper explains its operating
          points ("one polyp would be lost in the supine position at 14 vertices");
        - ``fp_sources`` (only if some table has an ``fp_source`` column, see
          :func:`fp_sources`) : {category: (L,) int} over :data:`FP_CATEGORIES` and
          "unlabelled" (empty or missing source), counting the kept false positives.
    """
    return method_metrics(candidate_tables, ground_truths, n_range=n_range, margin_mm=margin_mm).to_dict()


def method_metrics(
    candidate_tables,
    ground_truths,
    *,
    n_range=range(9, 17),
    margin_mm=DEFAULT_MARGIN_MM,
) -> CohortMetrics:
    """:func:`cohort_metrics` as a :class:`~ctc_cad.tasks.types.CohortMetrics` (same
    parameters; its fields are that dict's keys)."""
    if set(candidate_tables) != set(ground_truths):
        only_c = sorted(set(candidate_tables) - set(ground_truths))
        only_g = sorted(set(ground_truths) - set(candidate_tables))
        raise ValueError(f"datasets without ground truth {only_c}, without candidates {only_g}")
    ns = np.array(sorted({int(n) for n in n_range}), dtype=np.int64)
    if ns.size == 0 or ns.min() < 1:
        raise ValueError(f"n_range must hold positive integers, got {list(n_range)}")
    tally = _Tally(ns, any_sources=any("fp_source" in t for t in candidate_tables.values()))
    for ds in sorted(ground_truths):
        tally.add(ds, ground_truths[ds], candidate_tables[ds], margin_mm=margin_mm)
    return tally.metrics()


_SOURCE_NAMES = FP_CATEGORIES + ("unlabelled",)


class _Tally:
    """The counts of :func:`method_metrics`, one dataset at a time (L thresholds ``ns``)."""

    def __init__(self, ns, *, any_sources):
        L = ns.size
        self.ns = ns
        self.polyp_size = {}  # (patient, polyp_id) -> class
        self.found = {}  # (patient, polyp_id) -> (L,) bool
        self.fp_by_dataset = {}
        self.patient_of = {}
        self.tp_candidates = np.zeros(L, dtype=np.int64)
        self.best_n = {}  # (patient, polyp_id) -> {position: largest hitting cluster}
        self.any_sources = any_sources
        self.src_counts = {name: np.zeros(L, dtype=np.int64) for name in _SOURCE_NAMES}

    def add(self, ds, gt, table, *, margin_mm):
        if not isinstance(gt, Mapping) or "patient_id" not in gt:
            raise ValueError(f"ground truth of {ds!r} has no 'patient_id'")
        patient = str(gt["patient_id"])
        self.patient_of[ds] = patient
        polyps = list(gt.get("polyps", []))
        ids, _, diam = _polyp_arrays(polyps)
        names = {c for c, _, _ in SIZE_CLASSES}
        for p, pid, d in zip(polyps, ids, diam, strict=True):
            key = (patient, pid)
            given = p.get("size_class")  # the phantom's own class wins over the diameter
            self.polyp_size.setdefault(key, given if given in names else size_class(d))
            self.found.setdefault(key, np.zeros(self.ns.size, dtype=bool))
        n, pid = _polyp_ids_of(table, gt, margin_mm=margin_mm, dataset_id=ds)
        unknown = set(pid[pid != ""]) - set(ids)
        if unknown:
            raise ValueError(f"candidates of {ds!r} name polyps not in its ground truth: {sorted(unknown)}")
        kept = n[None, :] >= self.ns[:, None]  # (L, C)
        is_fp = pid == ""
        self.fp_by_dataset[ds] = (kept & is_fp[None, :]).sum(axis=1)
        self.tp_candidates += (kept & ~is_fp[None, :]).sum(axis=1)
        if self.any_sources:
            self._add_sources(ds, table, n, kept, is_fp)
        for p in set(pid[~is_fp]):
            self.found[(patient, p)] |= (kept & (pid == p)[None, :]).any(axis=1)
        pos = str(gt.get("position") or ds)
        for p in ids:
            slot = self.best_n.setdefault((patient, p), {})
            key = ds if pos in slot else pos
            slot[key] = int(n[pid == p].max()) if (pid == p).any() else 0

    def _add_sources(self, ds, table, n, kept, is_fp):
        src = table.get("fp_source")
        src = np.full(n.shape, "", dtype="<U1") if src is None else np.asarray(src).astype(str)
        if src.shape != n.shape:
            raise ValueError(f"candidate table of {ds!r}: fp_source has the wrong length")
        src = np.where(src == "", "unlabelled", src)
        bad = set(src[is_fp]) - set(_SOURCE_NAMES)
        if bad:
            raise ValueError(f"candidates of {ds!r} have unknown fp_source {sorted(bad)}")
        for name in _SOURCE_NAMES:
            self.src_counts[name] += (kept & (is_fp & (src == name))[None, :]).sum(axis=1)

    def metrics(self) -> CohortMetrics:
        L = self.ns.size
        datasets = sorted(self.fp_by_dataset)
        patients = sorted(set(self.patient_of.values()))
        fp = np.array([self.fp_by_dataset[d] for d in datasets]).reshape(len(datasets), L)
        fp_patient = np.array(
            [fp[[i for i, d in enumerate(datasets) if self.patient_of[d] == p]].sum(axis=0) for p in patients]
        ).reshape(len(patients), L)
        keys = sorted(self.found)
        hits = np.array([self.found[k] for k in keys], dtype=bool).reshape(len(keys), L)

        def _sens(f, t):
            return f / t if t else np.full(L, np.nan)

        by_size = {}
        for name, _, _ in SIZE_CLASSES:
            rows = [i for i, k in enumerate(keys) if self.polyp_size[k] == name]
            f = hits[rows].sum(axis=0).astype(np.int64)
            by_size[name] = SizeClassMetrics(len(rows), f, _sens(f, len(rows)))
        f_all = hits.sum(axis=0).astype(np.int64)
        return CohortMetrics(
            n=self.ns,
            n_datasets=len(datasets),
            n_patients=len(patients),
            total=len(keys),
            found=f_all,
            sensitivity=_sens(f_all, len(keys)),
            by_size=by_size,
            fp_total=fp.sum(axis=0).astype(np.int64),
            fp_per_dataset=fp.mean(axis=0) if len(datasets) else np.full(L, np.nan),
            fp_per_patient=fp_patient.mean(axis=0) if len(patients) else np.full(L, np.nan),
            tp_candidates=self.tp_candidates,
            best_n={f"{k[0]}/{k[1]}": self.best_n.get(k, {}) for k in keys},
            missed=[[f"{k[0]}/{k[1]}" for i, k in enumerate(keys) if not hits[i, j]] for j in range(L)],
            fp_sources=self.src_counts if self.any_sources else None,
        )


def operating_point(metrics, *, target_sensitivity):
    """The largest N whose sensitivity is at least ``target_sensitivity``, and its figures.

    Sensitivity does not increase with N, so this is the threshold with the fewest false
    positives at that sensitivity (the paper's choice: N = 13 for the kernel method and
    N = 16 for the two-stage method, both at 47/53).

    Parameters
    ----------
    metrics : dict
        From :func:`cohort_metrics`.
    target_sensitivity : float, keyword-only
        Fraction in [0, 1].

    Returns
    -------
    point : dict or None
        ``n``, ``sensitivity``, ``found``, ``total``, ``fp_per_dataset``, ``fp_per_patient``
        (plain Python numbers), or None if no N reaches the target.
    """
    t = float(target_sensitivity)
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"target_sensitivity must be in [0, 1], got {target_sensitivity}")
    total = int(metrics["total"])
    found = np.asarray(metrics["found"])
    # compare counts, not rounded fractions: 47/53 must reach a target of 47/53
    ok = found >= t * total - 1e-9 if total else np.zeros(found.shape, dtype=bool)
    if not ok.any():
        return None
    j = int(np.flatnonzero(ok)[np.argmax(np.asarray(metrics["n"])[ok])])

    def at(key):  # summary.json writes NaN as null; float64 reads it back as NaN
        return float(np.asarray(metrics[key], dtype=np.float64)[j])

    return {
        "n": int(np.asarray(metrics["n"])[j]),
        "sensitivity": at("sensitivity"),
        "found": int(found[j]),
        "total": total,
        "fp_per_dataset": at("fp_per_dataset"),
        "fp_per_patient": at("fp_per_patient"),
    }


def common_target_sensitivity(metrics_by_method) -> float:
    """The highest sensitivity every method reaches at some N (0 if one finds nothing).

    The methods are compared at this sensitivity (the paper's 47/53 for both of its methods):
    each at its :func:`operating_point` for it.

    Parameters
    ----------
    metrics_by_method : mapping of str -> metrics
        :class:`~ctc_cad.tasks.types.CohortMetrics` or their dicts (also from summary.json).
    """
    reach = []
    for m in metrics_by_method.values():
        found = np.asarray(m["found"], dtype=np.float64)
        total = int(m["total"])
        reach.append(float(found.max()) / total if total and found.size else 0.0)
    return min(reach) if reach else 0.0


def operating_thresholds(metrics_by_method, *, target_sensitivity=None, default_n: int = 9) -> dict[str, int]:
    """Per method, the N at which its candidates count as detected (the report's pages).

    The N of the method's :func:`operating_point` at ``target_sensitivity`` (default
    :func:`common_target_sensitivity`: every method at the same sensitivity); a method that
    misses the target gets the smallest N of its sweep (``default_n`` if it has none).
    """
    if target_sensitivity is None:
        target_sensitivity = common_target_sensitivity(metrics_by_method)
    out = {}
    for name, m in metrics_by_method.items():
        op = operating_point(m, target_sensitivity=target_sensitivity)
        if op is not None:
            out[name] = int(op["n"])
        else:
            ns = list(np.asarray(m.get("n", [default_n])).tolist())
            out[name] = int(min(ns)) if ns else int(default_n)
    return out


def fp_at_matched_sensitivity(metrics_a, metrics_b, *, target_sensitivity=None):
    """False positives of two methods at the same sensitivity (the paper's 33.5 vs 18.6).

    Parameters
    ----------
    metrics_a, metrics_b : dict
        From :func:`cohort_metrics` on the same cohort (``a`` is the baseline, e.g. kernel).
    target_sensitivity : float, optional, keyword-only
        Default: the highest sensitivity both methods reach (the smaller of their maxima).

    Returns
    -------
    comparison : dict
        ``target_sensitivity``, ``a`` and ``b`` (:func:`operating_point` results, None if a
        method misses the target), ``fp_reduction`` = 1 − FP_b / FP_a per dataset (NaN if
        undefined; the paper's 44.5 %).
    """
    if metrics_a["total"] != metrics_b["total"]:
        raise ValueError("the two metrics count different numbers of polyps: not the same cohort")
    if target_sensitivity is None:
        maxima = [np.nanmax(np.asarray(m["found"])) for m in (metrics_a, metrics_b)]
        total = metrics_a["total"]
        target_sensitivity = min(maxima) / total if total else 0.0
    a = operating_point(metrics_a, target_sensitivity=target_sensitivity)
    b = operating_point(metrics_b, target_sensitivity=target_sensitivity)
    red = math.nan
    if a is not None and b is not None and a["fp_per_dataset"] > 0:
        red = 1.0 - b["fp_per_dataset"] / a["fp_per_dataset"]
    return {"target_sensitivity": float(target_sensitivity), "a": a, "b": b, "fp_reduction": red}


def fp_sources(
    cand_zyx,
    labels_lookup=None,
    *,
    polyps=(),
    adjacent_mm=5.0,
    min_fraction=0.2,
):
    """Anatomical source of each (false-positive) candidate from structure labels near it.

    Parameters
    ----------
    cand_zyx : (C, 3) array_like of float
        Candidate centroids in mm (pass the false positives). Called with this argument
        only, ``fp_sources(samples)``, it is taken as the label samples themselves (no
        centroids: then ``polyps`` cannot be used).
    labels_lookup : callable or sequence of C array_like of int, optional
        Either ``f(zyx) -> labels`` returning the label values sampled near one centroid, or
        the samples themselves, one array per candidate (the workflow reads them from the
        labels volume, e.g. a 5 mm cube around each centroid). Label values as in
        ``docs/internal-api.md`` (0/9/10 air, 15 field-of-view padding, 1 body, 2 fat, 3 wall,
        4 fold, 5 polyp, 6 stool, 7/8 fluid, 11 bone, 12 metal, 18 calcification, 13 bladder,
        14 table, 16 stomach gas, 17 small-bowel gas).
    polyps : sequence of dict, keyword-only
        Ground truth (``centre_mm``, ``diameter_mm``, ``polyp_id``); a candidate within
        ``diameter/2 + adjacent_mm`` of a polyp centre is "polyp-adjacent".
    adjacent_mm : float, keyword-only
        Distance beyond a polyp's radius that still counts as adjacent (default 5 mm).
    min_fraction : float, keyword-only
        Share of the non-air samples a structure needs to name the source (default 0.2).

    Returns
    -------
    category : (C,) ndarray of str
        One of :data:`FP_CATEGORIES`. The first category, in the order polyp-adjacent,
        bone-metal, extracolonic, stool, fluid, fold, wall, whose labels make up at least
        ``min_fraction`` of the non-air samples; "other" when there is no non-air sample or no
        category reaches the share. Wall (with body and fat) comes last because every surface
        point touches some wall. Stomach and small-bowel gas count as (extracolonic) samples,
        not as air: a candidate on their surface is a segmentation error.
    """
    if labels_lookup is None:
        labels_lookup = list(cand_zyx)
        if len(polyps):
            raise ValueError("fp_sources: polyps need the candidate centroids as well as samples")
        c = np.zeros((len(labels_lookup), 3))
    else:
        c = _as_zyx(cand_zyx)
    if not 0.0 < min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in (0, 1], got {min_fraction}")
    if not (np.isfinite(adjacent_mm) and adjacent_mm >= 0):
        raise ValueError(f"adjacent_mm must be a non-negative number, got {adjacent_mm}")
    if callable(labels_lookup):
        samples = [labels_lookup(p) for p in c]
    else:
        samples = list(labels_lookup)
        if len(samples) != len(c):
            raise ValueError(f"labels_lookup has {len(samples)} samples for {len(c)} candidates")
    _, centres, diameters = _polyp_arrays(polyps)
    near = np.zeros(len(c), dtype=bool)
    if len(centres) and len(c):
        d = np.linalg.norm(c[:, None, :] - centres[None, :, :], axis=2)
        near = (d <= diameters[None, :] / 2 + adjacent_mm).any(axis=1)

    out = np.empty(len(c), dtype="<U14")
    for k, s in enumerate(samples):
        s = np.asarray(s).reshape(-1)
        if s.size and not np.issubdtype(s.dtype, np.integer):
            raise ValueError(f"label sample {k} must be integers, got dtype {s.dtype}")
        if near[k]:
            out[k] = "polyp-adjacent"
            continue
        tissue = s[~np.isin(s, _AIR_LABELS)]
        out[k] = "other"
        if tissue.size:
            for name, values in _LABEL_GROUPS.items():
                if np.isin(tissue, values).mean() >= min_fraction:
                    out[k] = name
                    break
    return out


def count_fp_sources(categories):
    """Counts per category, every name of :data:`FP_CATEGORIES` present (zeros included)."""
    cats = np.asarray(categories).astype(str).reshape(-1)
    unknown = set(cats) - set(FP_CATEGORIES)
    if unknown:
        raise ValueError(f"unknown false-positive categories: {sorted(unknown)}")
    return {name: int((cats == name).sum()) for name in FP_CATEGORIES}


def metrics_to_rows(metrics, **constant):
    """One row dict per threshold N (for a CSV writer), plain Python values.

    Columns: the ``constant`` ones first (e.g. ``method="kernel"``), then ``n``,
    ``sensitivity``, ``found``, ``total``, ``fp_per_dataset``, ``fp_per_patient``,
    ``fp_total``, and ``found_<class>`` / ``total_<class>`` for every size class.
    """
    rows = []
    for j, n in enumerate(np.asarray(metrics["n"]).tolist()):
        row = dict(constant)
        row.update(
            n=int(n),
            sensitivity=float(metrics["sensitivity"][j]),
            found=int(metrics["found"][j]),
            total=int(metrics["total"]),
            fp_per_dataset=float(metrics["fp_per_dataset"][j]),
            fp_per_patient=float(metrics["fp_per_patient"][j]),
            fp_total=int(metrics["fp_total"][j]),
        )
        for name, _, _ in SIZE_CLASSES:
            cls = metrics["by_size"][name]
            row[f"found_{name}"] = int(cls["found"][j])
            row[f"total_{name}"] = int(cls["total"])
        rows.append(row)
    return rows


def jsonable(obj):
    """A copy of ``obj`` with numpy arrays and scalars as lists and Python numbers.

    NaN becomes None (JSON has no NaN); tuples become lists; dict keys become str.
    """
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def fp_source_of(cand_zyx, polyp_ids, labels, *, spacing, origin, look_mm: float = 3.0) -> list[str]:
    """Where each false positive lands, from the structure labels around its centroid.

    Parameters
    ----------
    cand_zyx : (C, 3) array_like of float
        Candidate centroids, mm, (z, y, x).
    polyp_ids : sequence of C str
        Matched polyp per candidate ('' for a false positive); true positives get ''.
    labels : (Z, Y, X) array_like of int, or None
        The synthetic label volume (None: no labels, every source is '').
    spacing, origin : (3,) float
        Of the label volume, mm.
    look_mm : float
        Half-edge of the cube of labels sampled around each centroid (default 3 mm).

    Returns
    -------
    sources : list of C str, :func:`fp_sources` categories for false positives, '' otherwise.
    """
    zyx = np.asarray(cand_zyx, dtype=np.float64).reshape(-1, 3)
    if len(polyp_ids) != len(zyx):
        raise ValueError(f"polyp_ids has {len(polyp_ids)} entries for {len(zyx)} candidates")
    out = [""] * len(zyx)
    fp = [i for i in range(len(zyx)) if not polyp_ids[i]]
    if not fp or labels is None:
        return out
    spacing = np.asarray(spacing, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    shape = np.array(np.shape(labels))
    rad = np.maximum(np.round(look_mm / spacing).astype(int), 1)
    samples = []
    for i in fp:
        c = np.round((zyx[i] - origin) / spacing).astype(int)
        lo = np.clip(c - rad, 0, shape)
        hi = np.clip(c + rad + 1, 0, shape)
        samples.append(np.asarray(labels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]).ravel())
    for i, cat in zip(fp, fp_sources(samples), strict=True):
        out[i] = str(cat)
    return out


# ---- FROC analysis ---------------------------------------------------------------------------
# A candidate is kept at threshold t when its score >= t (higher = more polyp-like); any score
# works: the paper's filter is the FROC of score = n_vertices (or area_mm2), a classifier's is
# its probability. Polyps count once per patient, found in either position, as above.

__all__ += ["froc_inputs", "froc", "froc_bootstrap", "sensitivity_at_fp", "DEFAULT_BOOTSTRAP"]

# resamples of the per-patient bootstrap (2000: the Monte-Carlo error of a 95 % percentile
# bound is then well under a percentage point of sensitivity for cohorts of tens of patients)
DEFAULT_BOOTSTRAP = 2000


def froc_inputs(candidate_tables, ground_truths, *, score="n_vertices", margin_mm=DEFAULT_MARGIN_MM):
    """Per-patient scores that every FROC quantity is computed from.

    Parameters
    ----------
    candidate_tables, ground_truths : mapping of dataset_id -> dict
        As for :func:`cohort_metrics`; each table needs the ``score`` column (NaN: never
        kept) and ``polyp_id`` or ``z, y, x``.
    score : str, keyword-only
        Column used as the score (default ``n_vertices``: the paper's size filter).
    margin_mm : float, keyword-only
        Passed to :func:`match_candidates` for tables without ``polyp_id``.

    Returns
    -------
    inputs : dict
        ``patients`` (P,) sorted ids; ``n_datasets`` (P,) int; ``fp_scores``: list of P arrays,
        the scores of the patient's false positives (all its datasets); ``polyps``: list of
        P lists of ``(polyp_id, size_class, best_score)``, best_score the largest score of a
        candidate hitting the polyp in any of the patient's datasets (−inf if none does);
        ``score``: the column name.
    """
    if set(candidate_tables) != set(ground_truths):
        raise ValueError("candidate_tables and ground_truths must have the same datasets")
    names = {c for c, _, _ in SIZE_CLASSES}
    fp: dict[str, list] = {}
    best: dict[str, dict] = {}
    size: dict[str, dict] = {}
    n_ds: dict[str, int] = {}
    for ds in sorted(ground_truths):
        gt = ground_truths[ds]
        if not isinstance(gt, Mapping) or "patient_id" not in gt:
            raise ValueError(f"ground truth of {ds!r} has no 'patient_id'")
        patient = str(gt["patient_id"])
        n_ds[patient] = n_ds.get(patient, 0) + 1
        polyps = list(gt.get("polyps", []))
        ids, _, diam = _polyp_arrays(polyps)
        pb = best.setdefault(patient, {})
        ps = size.setdefault(patient, {})
        for p, pid, d in zip(polyps, ids, diam, strict=True):
            given = p.get("size_class")
            ps.setdefault(pid, given if given in names else size_class(d))
            pb.setdefault(pid, -math.inf)
        table = candidate_tables[ds]
        if score not in table:
            raise ValueError(f"candidate table of {ds!r} has no score column {score!r}")
        s = np.asarray(table[score], dtype=np.float64).reshape(-1)
        s = np.where(np.isnan(s), -math.inf, s)
        _, pid = _polyp_ids_of(
            {**table, "n_vertices": np.zeros(s.shape)}, gt, margin_mm=margin_mm, dataset_id=ds
        )
        if pid.shape != s.shape:
            raise ValueError(f"candidate table of {ds!r}: {score!r} has the wrong length")
        unknown = set(pid[pid != ""]) - set(ids)
        if unknown:
            raise ValueError(f"candidates of {ds!r} name polyps not in its ground truth: {sorted(unknown)}")
        fp.setdefault(patient, []).append(s[pid == ""])
        for p in set(pid[pid != ""]):
            pb[p] = max(pb[p], float(s[pid == p].max()))
    patients = sorted(n_ds)
    return {
        "score": score,
        "patients": patients,
        "n_datasets": np.array([n_ds[p] for p in patients], dtype=np.int64),
        "fp_scores": [np.concatenate(fp[p]) if fp[p] else np.empty(0) for p in patients],
        "polyps": [[(k, size[p][k], best[p][k]) for k in sorted(best[p])] for p in patients],
    }


def _froc_counts(inputs, thresholds):
    """(P, T) found polyps per class and all, (P, T) false positives, (P,) totals per class."""
    t = np.asarray(thresholds, dtype=np.float64)
    P = len(inputs["patients"])
    classes = [c for c, _, _ in SIZE_CLASSES]
    found = {c: np.zeros((P, t.size), dtype=np.int64) for c in classes}
    total = {c: np.zeros(P, dtype=np.int64) for c in classes}
    fp = np.zeros((P, t.size), dtype=np.int64)
    for i in range(P):
        s = np.sort(inputs["fp_scores"][i])
        fp[i] = s.size - np.searchsorted(s, t, side="left")  # scores >= t
        for _, cls, b in inputs["polyps"][i]:
            total[cls][i] += 1
            found[cls][i] += b >= t
    found_all = sum(found.values())
    total_all = sum(total.values())
    return found, found_all, total, total_all, fp


def _default_thresholds(inputs):
    scores = np.concatenate(
        inputs["fp_scores"] + [np.array([b for _, _, b in ps], dtype=np.float64) for ps in inputs["polyps"]]
    )
    scores = scores[np.isfinite(scores)]
    return np.unique(scores)[::-1]


def froc(inputs, *, thresholds=None):
    """The FROC curve: sensitivity against false positives, one point per score threshold.

    Parameters
    ----------
    inputs : dict
        From :func:`froc_inputs`.
    thresholds : (T,) array_like of float, optional, keyword-only
        Keep candidates with score ≥ t. Default: every distinct finite score, descending
        (each point of the curve).

    Returns
    -------
    curve : dict
        ``threshold`` (T,), ``found`` (T,) int, ``total`` int, ``sensitivity`` (T,) (NaN if
        no polyps), ``fp_total`` (T,) int, ``fp_per_dataset`` and ``fp_per_patient`` (T,),
        ``by_size`` {class: {"total", "found" (T,), "sensitivity" (T,)}}, ``n_patients``,
        ``n_datasets``, ``score``.

    Examples
    --------
    >>> gt = {"a": {"patient_id": "p", "polyps": [{"polyp_id": "q", "centre_mm": (0, 0, 0), "diameter_mm": 8}]}}
    >>> tab = {"a": {"score": np.array([3.0, 2.0, 1.0]), "polyp_id": ["", "q", ""]}}
    >>> c = froc(froc_inputs(tab, gt, score="score"))
    >>> c["threshold"].tolist(), c["sensitivity"].tolist(), c["fp_per_dataset"].tolist()
    ([3.0, 2.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 2.0])
    """
    t = _default_thresholds(inputs) if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"thresholds must be 1-D, got shape {t.shape}")
    found, found_all, total, total_all, fp = _froc_counts(inputs, t)
    n_ds = int(inputs["n_datasets"].sum())
    P = len(inputs["patients"])
    T = int(total_all.sum()) if P else 0

    def _sens(f, tot):
        return f / tot if tot else np.full(t.size, np.nan)

    fp_sum = fp.sum(axis=0)
    return {
        "score": inputs["score"],
        "threshold": t,
        "n_patients": P,
        "n_datasets": n_ds,
        "total": T,
        "found": found_all.sum(axis=0) if P else np.zeros(t.size, dtype=np.int64),
        "sensitivity": _sens(found_all.sum(axis=0), T) if P else np.full(t.size, np.nan),
        "fp_total": fp_sum,
        "fp_per_dataset": fp_sum / n_ds if n_ds else np.full(t.size, np.nan),
        "fp_per_patient": fp_sum / P if P else np.full(t.size, np.nan),
        "by_size": {
            c: {
                "total": int(total[c].sum()),
                "found": found[c].sum(axis=0),
                "sensitivity": _sens(found[c].sum(axis=0), int(total[c].sum())),
            }
            for c in found
        },
    }


def sensitivity_at_fp(curve, fp_levels, *, per="dataset", size=None):
    """Highest sensitivity of a FROC curve at no more than each false-positive rate.

    Parameters
    ----------
    curve : dict
        From :func:`froc` (thresholds descending, so false positives never decrease).
    fp_levels : (L,) array_like of float
        False positives per dataset (or per patient) allowed.
    per : {"dataset", "patient"}, keyword-only
    size : str or sequence of str, optional, keyword-only
        Size classes pooled (e.g. ``("medium", "large", "mass")`` for polyps ≥ 6 mm); default
        all polyps.

    Returns
    -------
    point : dict
        ``fp_level`` (L,), ``sensitivity`` (L,) (0 where even the strictest threshold has more
        false positives than the level, i.e. nothing is kept; NaN if there are no polyps),
        ``threshold`` (L,) (the lowest threshold meeting the level, +inf if none), ``fp`` (L,)
        the false positives at that threshold.
    """
    if per not in ("dataset", "patient"):
        raise ValueError(f"per must be 'dataset' or 'patient', got {per!r}")
    levels = np.asarray(fp_levels, dtype=np.float64).reshape(-1)
    fp = np.asarray(curve[f"fp_per_{per}"], dtype=np.float64)
    found, total = _pooled(curve, size)
    if fp.size == 0:  # no threshold at all (no candidate and no polyp hit): nothing is kept
        zero = np.zeros(len(levels))
        sens0 = zero if total else np.full(len(levels), np.nan)
        return {
            "fp_level": levels,
            "sensitivity": sens0,
            "threshold": np.full(len(levels), np.inf),
            "fp": zero,
        }
    ok = fp[None, :] <= levels[:, None] + 1e-12  # (L, T); thresholds descending
    # fp is non-decreasing along the curve: the last allowed index is the best point
    last = np.where(ok.any(axis=1), ok.shape[1] - 1 - np.argmax(ok[:, ::-1], axis=1), -1)
    sens = np.where(
        last >= 0, found[np.maximum(last, 0)] / total if total else np.nan, 0.0 if total else np.nan
    )
    thr = np.where(last >= 0, np.asarray(curve["threshold"], dtype=np.float64)[np.maximum(last, 0)], np.inf)
    fps = np.where(last >= 0, fp[np.maximum(last, 0)], 0.0)
    return {"fp_level": levels, "sensitivity": sens, "threshold": thr, "fp": fps}


def _pooled(curve, size):
    if size is None:
        return np.asarray(curve["found"], dtype=np.float64), int(curve["total"])
    classes = [size] if isinstance(size, str) else list(size)
    bad = set(classes) - {c for c, _, _ in SIZE_CLASSES}
    if bad:
        raise ValueError(f"unknown size classes {sorted(bad)}")
    found = sum(np.asarray(curve["by_size"][c]["found"], dtype=np.float64) for c in classes)
    return found, int(sum(curve["by_size"][c]["total"] for c in classes))


def froc_bootstrap(
    inputs,
    *,
    thresholds=None,
    fp_levels=(1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0),
    n_boot=DEFAULT_BOOTSTRAP,
    seed=0,
    level=0.95,
):
    """FROC with per-patient bootstrap confidence intervals.

    Patients (each with both positions, their polyps and their false positives) are resampled
    with replacement ``n_boot`` times (seeded, so the intervals are reproducible); each
    resample gives a curve, and the intervals are the percentiles (1 ± level)/2 of the
    resampled quantities.

    Parameters
    ----------
    inputs : dict
        From :func:`froc_inputs`.
    thresholds : (T,) array_like, optional, keyword-only
        As for :func:`froc`.
    fp_levels : (L,) array_like of float, keyword-only
        False positives per dataset at which sensitivity is read off (:func:`sensitivity_at_fp`).
    n_boot : int, keyword-only
        Resamples (default :data:`DEFAULT_BOOTSTRAP`).
    seed : int, keyword-only
        Seed of the resampling (numpy ``default_rng``).
    level : float, keyword-only
        Confidence level (default 0.95).

    Returns
    -------
    result : dict
        ``curve`` (:func:`froc`) with, per threshold, ``sensitivity_ci``, ``fp_per_dataset_ci``
        and ``fp_per_patient_ci`` (T, 2); ``at_fp``: {"all", "ge6mm"} each
        :func:`sensitivity_at_fp` per dataset plus ``sensitivity_ci`` (L, 2); ``n_boot``,
        ``seed``, ``level``.
    """
    if int(n_boot) != n_boot or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer, got {n_boot}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    curve = froc(inputs, thresholds=thresholds)
    t = curve["threshold"]
    found, found_all, total, total_all, fp = _froc_counts(inputs, t)
    P = len(inputs["patients"])
    W = _boot_weights(P, n_boot, seed)
    q = [(1 - level) / 2 * 100, (1 + level) / 2 * 100]
    with np.errstate(invalid="ignore", divide="ignore"):
        n_ds_b = W @ inputs["n_datasets"].astype(np.float64)
        fp_b = W @ fp
        fpd_b = fp_b / n_ds_b[:, None]
        fpp_b = fp_b / float(P) if P else fp_b
        sens_b = (W @ found_all) / (W @ total_all.astype(np.float64))[:, None]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # no polyps in a resample: NaN, ignored
        curve["sensitivity_ci"] = (
            np.nanpercentile(sens_b, q, axis=0).T if sens_b.size else np.empty((t.size, 2))
        )
    curve["fp_per_dataset_ci"] = np.percentile(fpd_b, q, axis=0).T
    curve["fp_per_patient_ci"] = np.percentile(fpp_b, q, axis=0).T
    at_fp = {
        name: _at_fp_with_ci(
            curve, fp_levels, classes, counts=(found, found_all, total, total_all), W=W, fpd_b=fpd_b, q=q
        )
        for name, classes in (("all", None), ("ge6mm", ("medium", "large", "mass")))
    }
    return {"curve": curve, "at_fp": at_fp, "n_boot": int(n_boot), "seed": int(seed), "level": float(level)}


def _at_fp_with_ci(curve, fp_levels, classes, *, counts, W, fpd_b, q):
    """:func:`sensitivity_at_fp` of ``curve`` for some size classes, with its bootstrap interval
    (``sensitivity_ci`` (L, 2)) from resample weights ``W`` (B, P) and FP rates ``fpd_b`` (B, T)."""
    found, found_all, total, total_all = counts
    t = curve["threshold"]
    point = sensitivity_at_fp(curve, fp_levels, size=classes)
    f = found_all if classes is None else sum(found[c] for c in classes)
    tot = total_all if classes is None else sum(total[c] for c in classes)
    sb = np.empty((W.shape[0], point["fp_level"].size))
    for b in range(W.shape[0]):
        boot = {"threshold": t, "fp_per_dataset": fpd_b[b], "found": W[b] @ f, "total": float(W[b] @ tot)}
        sb[b] = sensitivity_at_fp(boot, fp_levels)["sensitivity"]
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        point["sensitivity_ci"] = (
            np.nanpercentile(sb, q, axis=0).T if np.isfinite(sb).any() else np.full((sb.shape[1], 2), np.nan)
        )
    return point


def _boot_weights(P: int, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, P) resample weights: how often each patient is drawn; every pooled count of a
    resample is then ``W @ counts`` (one seeded stream, shared by every bootstrap here)."""
    rng = np.random.default_rng(seed)
    if not P:
        return np.zeros((int(n_boot), 0))
    return np.stack([np.bincount(rng.integers(0, P, P), minlength=P) for _ in range(int(n_boot))]).astype(
        np.float64
    )


def size_class_bootstrap(inputs, *, thresholds, n_boot=DEFAULT_BOOTSTRAP, seed=0, level=0.95):
    """Per-polyp sensitivity of each size class with per-patient bootstrap intervals.

    The resamples are those of :func:`froc_bootstrap` with the same ``seed`` (patients with
    both positions, their polyps and false positives); a resample without a polyp of a class
    has no sensitivity for it and is left out of that class's percentiles.

    Parameters
    ----------
    inputs : dict
        From :func:`froc_inputs`.
    thresholds : (T,) array_like of float, keyword-only
        Keep candidates with score ≥ t.
    n_boot, seed, level : keyword-only
        As for :func:`froc_bootstrap`.

    Returns
    -------
    by_size : dict
        {class: {"total" int, "found" (T,) int, "sensitivity" (T,), "sensitivity_ci" (T, 2)}}
        for every class of :data:`SIZE_CLASSES` (NaN where the class has no polyp).
    """
    t = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    found, _, total, _, _ = _froc_counts(inputs, t)
    W = _boot_weights(len(inputs["patients"]), n_boot, seed)
    q = [(1 - level) / 2 * 100, (1 + level) / 2 * 100]
    out = {}
    for c, f in found.items():
        tot = int(total[c].sum())
        with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # classes absent from a resample: NaN
            sens_b = (W @ f) / (W @ total[c].astype(np.float64))[:, None]
            ci = np.nanpercentile(sens_b, q, axis=0).T if tot else np.full((t.size, 2), np.nan)
        out[c] = {
            "total": tot,
            "found": f.sum(axis=0),
            "sensitivity": f.sum(axis=0) / tot if tot else np.full(t.size, np.nan),
            "sensitivity_ci": ci,
        }
    return out


__all__ += ["size_class_bootstrap", "froc_thresholds", "froc_summary"]


def froc_thresholds(inputs, *, max_points=200):
    """A short threshold list that keeps every FROC sensitivity-at-FP value exact.

    Sensitivity changes only at the polyps' best scores, so the lowest threshold meeting a
    false-positive level has the sensitivity of the lowest polyp score at or above it: all
    polyp scores plus ``max_points`` quantiles of the false positives' scores (for the shape of
    the curve) give the same :func:`sensitivity_at_fp` as every distinct score, resampled or not.
    """
    fp = np.concatenate(inputs["fp_scores"]) if inputs["fp_scores"] else np.empty(0)
    fp = fp[np.isfinite(fp)]
    polyp = np.array([b for ps in inputs["polyps"] for _, _, b in ps], dtype=np.float64)
    grid = np.quantile(fp, np.linspace(0.0, 1.0, max_points)) if fp.size else np.empty(0)
    t = np.unique(np.concatenate([grid, polyp[np.isfinite(polyp)]]))[::-1]
    return t


def froc_summary(candidate_tables, ground_truths, *, score="n_vertices", n_boot=DEFAULT_BOOTSTRAP, seed=0):
    """JSON-ready FROC with bootstrap intervals (summary.json's ``froc`` entries).

    Returns
    -------
    entry : dict
        ``score``, ``n_boot``, ``seed``, ``level``, ``n_patients``, ``n_datasets``, ``total``;
        ``curve``: lists ``threshold``, ``sensitivity``, ``sensitivity_ci`` ([lo, hi] per
        point), ``fp_per_dataset``, ``fp_per_dataset_ci``, ``fp_per_patient``,
        ``fp_per_patient_ci``, and ``by_size`` {class: {"total", "found", "sensitivity",
        "sensitivity_ci"}} (:func:`size_class_bootstrap`, the same resamples); ``at_fp``:
        {"all", "ge6mm"} each {"fp_level", "sensitivity", "sensitivity_ci", "threshold", "fp"}
        at 1, 2, 3, 4, 6, 8 and 10 false positives per dataset.
    """
    inputs = froc_inputs(candidate_tables, ground_truths, score=score)
    r = froc_bootstrap(inputs, thresholds=froc_thresholds(inputs), n_boot=n_boot, seed=seed)
    c = r["curve"]
    keys = (
        "threshold",
        "sensitivity",
        "sensitivity_ci",
        "fp_per_dataset",
        "fp_per_dataset_ci",
        "fp_per_patient",
        "fp_per_patient_ci",
    )
    curve = {k: c[k] for k in keys}
    curve["by_size"] = size_class_bootstrap(
        inputs, thresholds=c["threshold"], n_boot=n_boot, seed=seed, level=r["level"]
    )
    return jsonable(
        {
            "score": score,
            "n_boot": r["n_boot"],
            "seed": r["seed"],
            "level": r["level"],
            "n_patients": c["n_patients"],
            "n_datasets": c["n_datasets"],
            "total": c["total"],
            "curve": curve,
            "at_fp": r["at_fp"],
        }
    )
