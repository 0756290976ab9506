"""Hand-made inputs shared by several test files: a two-patient cohort (supine + prone each) with
known candidate tables (evaluation, FROC and report tests) and small logistic models in the
shipped JSON form (classifier and matching tests)."""

from __future__ import annotations

import numpy as np


def polyp(pid, centre, diameter):
    return {"polyp_id": pid, "centre_mm": centre, "diameter_mm": diameter}


def table(rows):
    """A candidate table from (n_vertices, polyp_id) rows ('' for a false positive)."""
    return {
        "n_vertices": np.array([r[0] for r in rows], dtype=np.int64),
        "polyp_id": np.array([r[1] for r in rows], dtype="<U8"),
    }


def hand_truth():
    """P1: p1 small (4 mm), p2 medium; P2: q1 mass, and a different polyp also called 'p1'
    (large)."""
    p1 = [polyp("p1", (0, 0, 0), 4.0), polyp("p2", (50, 0, 0), 8.0)]
    p2 = [polyp("q1", (0, 0, 0), 25.0), polyp("p1", (80, 0, 0), 12.0)]
    return {
        "A": {"patient_id": "P1", "position": "supine", "polyps": p1},
        "B": {"patient_id": "P1", "position": "prone", "polyps": p1},
        "C": {"patient_id": "P2", "position": "supine", "polyps": p2},
        "D": {"patient_id": "P2", "position": "prone", "polyps": p2},
    }


def hand_cohort():
    """(tables, truth): P2's own p1 is never hit; dataset D has no candidate."""
    tables = {
        "A": table([(10, "p1"), (20, ""), (9, "")]),
        "B": table([(15, "p2"), (12, "p1"), (30, "")]),
        "C": table([(11, "q1"), (16, "")]),
        "D": table([]),
    }
    return tables, hand_truth()


def logistic_model(
    features, coef, *, scale=None, fill=None, transform=None, intercept=0.0, threshold=0.5, **extra
):
    """A ctc-cad-classifier logistic model dict (not yet validated): zero means, unit scales,
    no transform and zero fill unless given, the paper's N = 9 as ``min_vertices``."""
    n = len(features)
    return {
        "format": "ctc-cad-classifier",
        "version": 1,
        "kind": "logistic",
        "features": list(features),
        "transform": list(transform or ["none"] * n),
        "fill": list(fill or [0.0] * n),
        "mean": [0.0] * n,
        "scale": list(scale or [1.0] * n),
        "coef": list(coef),
        "intercept": intercept,
        "threshold": threshold,
        "min_vertices": 9,
        **extra,
    }
