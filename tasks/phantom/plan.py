"""Cohort plan: which polyps (size class, diameter, shape) each patient of a cohort has."""

from __future__ import annotations

import numpy as np

from .geometry import rng_for
from .params import (
    FLAT_MAX_DIAMETER_MM,
    MAX_POLYPS_PER_PATIENT,
    PAPER_COUNTS,
    PAPER_PATIENTS,
    PATIENT_WEIGHT_GAMMA,
    SHAPE_MIX,
    SIZE_CLASSES,
)

__all__ = ["cohort_plan"]


def _class_counts(n_patients):
    if n_patients == PAPER_PATIENTS:
        return dict(PAPER_COUNTS)
    f = n_patients / PAPER_PATIENTS
    counts = {k: int(round(v * f)) for k, v in PAPER_COUNTS.items()}
    if n_patients >= 4:
        counts = {k: max(1, v) for k, v in counts.items()}
    return counts


def cohort_plan(n_patients=29, *, seed=0):
    """Which polyps (size class, diameter, shape) each patient of a cohort has.

    For the default 29 patients the plan holds exactly the seed paper's 5 small (1-5 mm),
    12 medium (6-9 mm), 15 large (10-19 mm) and 21 mass (>= 20 mm) polyps; other cohort sizes
    scale these counts proportionally (at least one per class when ``n_patients >= 4``).
    Shapes follow the clinical mix (sessile ~50 %, pedunculated ~44 %, flat ~6 %; masses mostly
    sessile). Polyps are spread unevenly (some patients have none, at most 5 each).

    Parameters
    ----------
    n_patients : int
        Number of patients, >= 1.
    seed : int, keyword-only
        Cohort seed; every patient's and dataset's random stream derives from it.

    Returns
    -------
    plan : list of dict
        One entry per patient: ``patient_id`` ("P001"...), ``index`` (1-based), ``seed``,
        ``polyps`` (list of dicts ``polyp_id`` ("P001-01"), ``size_class``, ``diameter_mm``,
        ``shape`` in {"sessile", "pedunculated", "flat"}).

    Examples
    --------
    >>> plan = cohort_plan(29, seed=0)
    >>> sum(len(p["polyps"]) for p in plan)
    53
    """
    if isinstance(n_patients, bool) or not isinstance(n_patients, (int, np.integer)) or n_patients < 1:
        raise ValueError(f"n_patients must be a positive integer, got {n_patients!r}")
    n_patients = int(n_patients)
    rng = rng_for(seed, 0)
    counts = _class_counts(n_patients)
    classes = [c for c in ("small", "medium", "large", "mass") for _ in range(counts[c])]
    shapes = _shapes(rng, classes)
    diam = [float(rng.uniform(*SIZE_CLASSES[c])) for c in classes]
    for i, s in enumerate(shapes):
        if s == "flat":
            diam[i] = min(diam[i], FLAT_MAX_DIAMETER_MM)
    owner = _owners(rng, len(classes), n_patients)
    plan = []
    for k in range(n_patients):
        pid = f"P{k + 1:03d}"
        mine = sorted(np.flatnonzero(owner == k), key=lambda j: -diam[j])
        polyps = [
            {
                "polyp_id": f"{pid}-{m + 1:02d}",
                "size_class": classes[j],
                "diameter_mm": round(diam[j], 2),
                "shape": shapes[j],
            }
            for m, j in enumerate(mine)
        ]
        plan.append({"patient_id": pid, "index": k + 1, "seed": int(seed), "polyps": polyps})
    return plan


def _shapes(rng, classes):
    """Shapes of the polyps: masses mostly sessile; flat lesions among the non-masses."""
    n = len(classes)
    shapes = ["sessile"] * n
    idx_mass = [i for i, c in enumerate(classes) if c == "mass"]
    idx_other = [i for i, c in enumerate(classes) if c != "mass"]
    n_flat = min(len(idx_other), int(round(SHAPE_MIX["flat"] * n)))
    n_ped = int(round(SHAPE_MIX["pedunculated"] * n))
    n_ped_mass = min(len(idx_mass), int(round(SHAPE_MIX["pedunculated_of_masses"] * len(idx_mass))))
    n_ped_other = min(len(idx_other) - n_flat, n_ped - n_ped_mass)
    other = list(rng.permutation(idx_other))
    for i in other[:n_flat]:
        shapes[i] = "flat"
    for i in other[n_flat : n_flat + n_ped_other]:
        shapes[i] = "pedunculated"
    for i in list(rng.permutation(idx_mass))[:n_ped_mass]:
        shapes[i] = "pedunculated"
    return shapes


def _owners(rng, n, n_patients):
    """The patient of each polyp: overdispersed (some patients none, a few several)."""
    cap = MAX_POLYPS_PER_PATIENT
    if n > cap * n_patients:
        raise ValueError(f"{n} polyps do not fit {n_patients} patients at {cap} each")
    w = rng.gamma(PATIENT_WEIGHT_GAMMA, size=n_patients)
    owner = np.empty(n, dtype=np.int64)
    load = np.zeros(n_patients, dtype=np.int64)
    for j in rng.permutation(n):
        p = w * (load < cap)
        k = int(rng.choice(n_patients, p=p / p.sum()))
        owner[j] = k
        load[k] += 1
    if n_patients >= 3 and (load > 0).all():
        # keep at least one polyp-free patient: move the lightest patient's polyps away
        k = int(np.argmin(load))
        for j in np.flatnonzero(owner == k):
            p = (w * (load < cap)).copy()
            p[k] = 0
            t = int(rng.choice(n_patients, p=p / p.sum()))
            owner[j] = t
            load[t] += 1
        load[k] = 0
    return owner
