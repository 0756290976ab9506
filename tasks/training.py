"""Fitting the candidate classifier (scikit-learn) and exporting it as a JSON model.

Pure functions on candidate tables (dicts of (C,) arrays, one per dataset, with the feature
columns and ``polyp_id``) and ground truths (as for :func:`tasks.evaluation.cohort_metrics`).
The exported model is scored by :mod:`tasks.classifier` without scikit-learn.

Cross-validation is by patient (GroupKFold: both positions of a patient are in the same fold),
and the operating point is chosen on the out-of-fold scores of the training cohort only: the
lowest threshold whose false positives per dataset do not exceed ``fp_target`` (or, with
``fp_confidence``, whose per-patient bootstrap upper bound does not).

A model of several estimators (``methods``) is trained on all their candidates at once, with a
``method=<name>`` indicator feature for each but the first; its FROC (in cross-validation and
in use) counts marks: candidates within ``merge_mm`` of a higher-scoring one merge into its
mark (:func:`tasks.classifier.merge_marks`), and a mark is a hit or a false positive once.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

from .candidates import RULES
from .classifier import (
    METHOD_FEATURE,
    MODEL_FORMAT,
    RULE_FEATURE,
    feature_matrix,
    merge_marks,
    predict_proba,
    validate_model,
)
from .evaluation import froc, froc_bootstrap, froc_inputs, froc_thresholds, jsonable, sensitivity_at_fp
from .features import FEATURE_NAMES
from .matching import MATCH_FEATURES

__all__ = [
    "MODEL_FEATURES",
    "FEATURE_GROUPS",
    "DEFAULT_MERGE_MM",
    "training_arrays",
    "fit_model",
    "export_model",
]

# model inputs: the features, the supine-prone match and the paper's mean sphericity index;
# heavy-tailed ones log1p
MODEL_FEATURES = (*FEATURE_NAMES, *MATCH_FEATURES, "mean_SI")
_LOG1P = {
    "n_vertices",
    "area_mm2",
    "hu_sd",
    "texture_hu_per_mm",
    "fluid_distance_mm",
    "elongation",
    "match_distance_mm",
}
FEATURE_GROUPS = {
    "size": ("n_vertices", "area_mm2"),
    "curvature": (
        "mean_H",
        "sd_H",
        "mean_K",
        "sd_K",
        "mean_shape_index",
        "sd_shape_index",
        "mean_curvedness",
        "sd_curvedness",
        "mean_SI",
    ),
    "geometry": ("height_mm", "elongation"),
    "attenuation": ("hu_mean", "hu_sd", "air_fraction", "tagged_fraction", "texture_hu_per_mm"),
    "position": ("normal_gravity_cos", "dependent", "fluid_distance_mm"),
    "correspondence": MATCH_FEATURES,
}
GE6 = ("medium", "large", "mass")
# candidates of several estimators closer than this are one mark: the spot of one finding (a
# polyp's clusters of two estimators lie 1-3 mm apart; two findings are rarely within 5 mm)
DEFAULT_MERGE_MM = 5.0


def _raw_matrix(table, features, transform):
    """Transformed (C, F) matrix with NaN kept (the fill comes from the training medians)."""
    stub = {"features": list(features), "transform": list(transform), "fill": np.full(len(features), np.nan)}
    return feature_matrix(table, stub)


def training_arrays(tables, *, features=MODEL_FEATURES, min_vertices=1, methods=None):
    """Stack candidate tables: X (N, F) transformed (NaN kept), y (N,) 1 = hits a polyp,
    dataset index (N,), and the row of each sample in its table.

    Candidates with fewer than ``min_vertices`` vertices, or (with ``methods``) of another
    estimator (column ``method``), are left out.
    """
    transform = ["log1p" if f in _LOG1P else "none" for f in features]
    Xs, ys, ds, rows = [], [], [], []
    for i, name in enumerate(sorted(tables)):
        t = tables[name]
        n = np.asarray([float(v) for v in t["n_vertices"]])
        keep = n >= min_vertices
        if methods is not None:
            keep &= np.isin(np.asarray(t["method"]).astype(str), list(methods))
        X = _raw_matrix(t, features, transform)
        Xs.append(X[keep])
        ys.append((np.asarray(t["polyp_id"]).astype(str) != "")[keep].astype(np.int64))
        ds.append(np.full(int(keep.sum()), i))
        rows.append(np.flatnonzero(keep))
    cat = np.concatenate
    return cat(Xs) if Xs else np.empty((0, len(features))), cat(ys), cat(ds), cat(rows), transform


def _estimator(kind, seed):
    from sklearn.ensemble import GradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if kind == "logistic":
        # balanced classes: polyps are a few per cent of the candidates
        return make_pipeline(
            StandardScaler(), LogisticRegression(C=1.0, class_weight="balanced", max_iter=10000)
        )
    if kind == "gradient-boosting":
        return GradientBoostingClassifier(
            n_estimators=150, max_depth=3, learning_rate=0.05, subsample=0.8, random_state=seed
        )
    raise ValueError(f"kind must be 'logistic' or 'gradient-boosting', got {kind!r}")


def export_model(est, *, kind, features, transform, fill, threshold, min_vertices, training=None):
    """The JSON model dict of a fitted estimator (see :mod:`tasks.classifier`)."""
    model = {
        "format": MODEL_FORMAT,
        "version": 1,
        "kind": kind,
        "features": list(features),
        "transform": list(transform),
        "fill": [float(v) for v in fill],
        "threshold": float(threshold),
        "min_vertices": int(min_vertices),
    }
    if kind == "logistic":
        scaler, lr = est.steps[0][1], est.steps[-1][1]
        model.update(
            mean=scaler.mean_.tolist(),
            scale=scaler.scale_.tolist(),
            coef=lr.coef_[0].tolist(),
            intercept=float(lr.intercept_[0]),
        )
    else:
        p = float(est.init_.class_prior_[1])
        trees = []
        for t in est.estimators_[:, 0]:
            tr = t.tree_
            trees.append(
                {
                    "children_left": tr.children_left.tolist(),
                    "children_right": tr.children_right.tolist(),
                    "feature": tr.feature.tolist(),
                    "threshold": tr.threshold.tolist(),
                    "value": tr.value[:, 0, 0].tolist(),
                }
            )
        model.update(init=math.log(p / (1 - p)), learning_rate=float(est.learning_rate), trees=trees)
    if training is not None:
        model["training"] = jsonable(training)
    return model


def _oof_scores(X, y, groups, *, kind, seed, n_splits):
    from sklearn.model_selection import GroupKFold

    oof = np.full(len(y), np.nan)
    for tr, te in GroupKFold(n_splits=n_splits).split(X, y, groups):
        if len(set(y[tr])) < 2:
            continue
        est = _estimator(kind, seed).fit(X[tr], y[tr])
        oof[te] = est.predict_proba(X[te])[:, 1]
    return oof


def _scored_tables(tables, scores, ds, rows, merge_mm=None):
    """Per dataset the scores of its rows (NaN: not scored); with ``merge_mm`` only the first
    candidate of each mark keeps its score (the others are part of that mark)."""
    out = {}
    for i, name in enumerate(sorted(tables)):
        t = tables[name]
        s = np.full(len(t["n_vertices"]), np.nan)  # left-out small candidates: never kept
        s[rows[ds == i]] = scores[ds == i]
        if merge_mm is not None:
            zyx = np.stack([np.asarray(t[c], dtype=np.float64) for c in "zyx"], axis=1).reshape(-1, 3)
            mark = merge_marks(zyx, s, radius_mm=merge_mm)
            s = np.where(mark == np.arange(len(s)), s, np.nan)
        out[name] = {"score": s, "polyp_id": np.asarray(t["polyp_id"]).astype(str)}
    return out


class _Cohort(NamedTuple):
    """The training samples of :func:`fit_model`, NaN filled, with their patient folds."""

    Xf: np.ndarray  # (N, F) transformed features, NaN replaced by ``fill``
    y: np.ndarray  # (N,) 1 = hits a polyp
    ds: np.ndarray  # (N,) index of the dataset (sorted names)
    rows: np.ndarray  # (N,) row in that dataset's table
    groups: np.ndarray  # (N,) patient of each sample
    n_patients: int
    folds: int
    fill: np.ndarray  # (F,) training medians (0 for an all-NaN feature)
    transform: list
    merge_mm: float | None  # marks of several estimators' candidates (None: one estimator)


def _training_cohort(
    tables, truths, *, features, min_vertices, n_splits, methods=None, merge_mm=None
) -> _Cohort:
    """Stack, check and NaN-fill the candidates of ``tables``; patient of each sample."""
    if set(tables) != set(truths):
        raise ValueError("tables and truths must have the same datasets")
    X, y, ds, rows, transform = training_arrays(
        tables, features=features, min_vertices=min_vertices, methods=methods
    )
    if y.sum() == 0 or y.sum() == len(y):
        raise ValueError("training needs candidates that hit polyps and candidates that do not")
    names = sorted(tables)
    patient_of = np.array([str(truths[n]["patient_id"]) for n in names])
    groups = patient_of[ds]
    n_patients = len(set(groups))
    k = max(2, min(n_splits, n_patients))
    if n_patients < 2:
        raise ValueError("patient-level cross-validation needs at least two patients")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN feature: filled with 0 below
        fill = np.nanmedian(np.where(np.isfinite(X), X, np.nan), axis=0)
    fill = np.where(np.isfinite(fill), fill, 0.0)
    Xf = np.where(np.isfinite(X), X, fill[None, :])
    return _Cohort(Xf, y, ds, rows, groups, n_patients, k, fill, transform, merge_mm)


def _cv_froc(cohort: _Cohort, cols, tables, truths, *, kind, seed, inputs=False):
    """Out-of-fold FROC curve (:func:`tasks.evaluation.froc`) on the feature columns ``cols``
    (with ``inputs``: also its :func:`tasks.evaluation.froc_inputs`)."""
    c = cohort
    oof = _oof_scores(c.Xf[:, cols], c.y, c.groups, kind=kind, seed=seed, n_splits=c.folds)
    inp = froc_inputs(_scored_tables(tables, oof, c.ds, c.rows, c.merge_mm), truths, score="score")
    curve = froc(inp, thresholds=froc_thresholds(inp))
    return (curve, inp) if inputs else curve


def _confident_threshold(inp: dict, *, fp_target: float, confidence: float, seed: int) -> float:
    """Lowest out-of-fold threshold whose per-patient bootstrap ``confidence`` quantile of the
    false positives per dataset is at most ``fp_target`` (+inf if none is).

    Out-of-fold false positives of a few training patients are an estimate: a held-out cohort
    meets the target more often when the operating point leaves that estimate's spread as margin.
    """
    b = froc_bootstrap(
        inp, thresholds=froc_thresholds(inp), fp_levels=[fp_target], level=2 * confidence - 1, seed=seed
    )
    c = b["curve"]
    upper = np.asarray(c["fp_per_dataset_ci"], dtype=np.float64).reshape(-1, 2)[:, 1]
    ok = np.flatnonzero(upper <= fp_target)  # thresholds descend: false positives never fall
    return float(np.asarray(c["threshold"])[ok[-1]]) if len(ok) else math.inf


def _operating_point(curve: dict, *, fp_target, folds: int, threshold=None) -> tuple[float, dict]:
    """Threshold at ``fp_target`` false positives per dataset (or the given ``threshold``, e.g.
    :func:`_confident_threshold`) and the cross-validation summary."""
    levels = sorted({1.0, 2.0, 3.0, 4.0, 6.0, float(fp_target)})
    op = sensitivity_at_fp(curve, [fp_target])
    if threshold is None:
        threshold = float(op["threshold"][0])
    if not math.isfinite(threshold):
        threshold = 1.0  # nothing meets the target: detect nothing rather than everything
    th = np.asarray(curve["threshold"], dtype=np.float64)
    kept = np.flatnonzero(th >= threshold)  # the curve's point at this threshold
    at = int(kept[-1]) if len(kept) else None
    found, total = _ge6_counts(curve)
    cv = {
        "folds": folds,
        "fp_levels": levels,
        "sensitivity_all": sensitivity_at_fp(curve, levels)["sensitivity"],
        "sensitivity_ge6mm": sensitivity_at_fp(curve, levels, size=GE6)["sensitivity"],
        "operating_point": {
            "threshold": threshold,
            "fp_per_dataset": float(curve["fp_per_dataset"][at]) if at is not None else 0.0,
            "sensitivity_all": float(curve["sensitivity"][at]) if at is not None else 0.0,
            "sensitivity_ge6mm": float(found[at] / total) if at is not None and total else 0.0,
        },
    }
    return threshold, cv


def _ge6_counts(curve: dict) -> tuple[np.ndarray, int]:
    """Polyps >= 6 mm found at each threshold of a FROC curve, and their number."""
    found = sum(np.asarray(curve["by_size"][k]["found"], dtype=np.int64) for k in GE6)
    return found, int(sum(curve["by_size"][k]["total"] for k in GE6))


def _ablation(cohort: _Cohort, tables, truths, *, features, fp_target, kind, seed) -> dict:
    """Out-of-fold sensitivities at ``fp_target`` without each of :data:`FEATURE_GROUPS`."""
    abl = {}
    for g, members in FEATURE_GROUPS.items():
        cols = [i for i, f in enumerate(features) if f not in members]
        c = _cv_froc(cohort, cols, tables, truths, kind=kind, seed=seed)
        abl[g] = {
            "sensitivity_ge6mm_at_target": float(
                sensitivity_at_fp(c, [fp_target], size=GE6)["sensitivity"][0]
            ),
            "sensitivity_all_at_target": float(sensitivity_at_fp(c, [fp_target])["sensitivity"][0]),
            # lower rates too: a model at its ceiling at the target shows what a group adds here
            "fp_levels": [1.0, 2.0],
            "sensitivity_ge6mm_at_levels": sensitivity_at_fp(c, [1.0, 2.0], size=GE6)["sensitivity"].tolist(),
        }
    return abl


def _feature_weights(est, *, kind, features) -> list:
    """``{"feature", "weight"}`` of the fitted estimator, largest magnitude first."""
    if kind == "logistic":
        w = est.steps[-1][1].coef_[0]  # per SD of the standardised feature
    else:
        w = est.feature_importances_
    weights = sorted(zip(features, (float(v) for v in w), strict=True), key=lambda t: -abs(t[1]))
    return [{"feature": f, "weight": v} for f, v in weights]


def _checked_export(est, Xf: np.ndarray, **export) -> dict:
    """:func:`export_model`, checked to reproduce the estimator on ``Xf`` (pure-numpy scorer)."""
    model = export_model(est, **export)
    m = validate_model(model)
    ref = est.predict_proba(Xf)[:, 1]
    if not np.allclose(predict_proba(m, Xf), ref, rtol=0, atol=1e-9):
        raise AssertionError("exported model does not reproduce scikit-learn")
    return model


def fit_model(
    tables,
    truths,
    *,
    kind="logistic",
    fp_target=3.0,
    min_vertices=9,
    features=MODEL_FEATURES,
    seed=0,
    n_splits=5,
    ablation=True,
    methods=None,
    merge_mm=DEFAULT_MERGE_MM,
    fp_confidence=None,
    rules=("paper",),
):
    """Train, cross-validate by patient, choose the operating point, export.

    (Long by its docstring: the body is the sequence of steps, each a helper above.)

    Parameters
    ----------
    tables : mapping of dataset_id -> dict of (C,) arrays
        Candidates with every name of ``features``, ``n_vertices`` and ``polyp_id``.
    truths : mapping of dataset_id -> dict
        ``patient_id`` and ``polyps`` per dataset (:func:`tasks.evaluation.froc_inputs`).
    kind : {"logistic", "gradient-boosting"}, keyword-only
    fp_target : float, keyword-only
        False positives per dataset at the operating point (out-of-fold, training cohort).
    min_vertices : int, keyword-only
        Candidates smaller than this are neither trained on nor scored (default 9: the paper's
        smallest N).
    seed : int, keyword-only
        Of the gradient-boosting subsampling.
    n_splits : int, keyword-only
        Patient folds (at most the number of patients).
    ablation : bool, keyword-only
        Also cross-validate without each feature group (:data:`FEATURE_GROUPS`).
    methods : sequence of str, optional, keyword-only
        Train one model on the candidates of these estimators together (tables need
        ``method`` and ``z, y, x``): ``method=<name>`` indicator features are added for all
        but the first, and the FROC counts marks (candidates within ``merge_mm`` mm of a
        higher-scoring one are one mark). Default: every row, no marks (one estimator).
    merge_mm : float, keyword-only
        Radius of a mark (with ``methods``).
    fp_confidence : float, optional, keyword-only
        In (0.5, 1): the operating point is the lowest threshold whose per-patient bootstrap
        ``fp_confidence`` quantile of the out-of-fold false positives per dataset is at most
        ``fp_target`` (a margin for the transfer to another cohort); default: the out-of-fold
        false positives themselves.
    rules : sequence of str, keyword-only
        Candidate rules trained on (``tasks.candidates.RULES``; a table's column ``rule``,
        absent: every row is the paper's filter). Several: ``rule=<name>`` indicator features
        for all but the first; needs ``methods`` (the rules' candidates of one spot are merged
        into marks).

    Returns
    -------
    model : dict
        JSON model; ``training`` holds the cohort counts, the out-of-fold FROC points, the
        feature weights and the ablation.
    """
    if methods is not None:
        methods = [str(m) for m in methods]
        if not methods:
            raise ValueError("methods must name at least one estimator")
        features = (*features, *(f"{METHOD_FEATURE}{m}" for m in methods[1:]))
    rules = [str(r) for r in rules]
    if not rules or set(rules) - set(RULES) or len(set(rules)) != len(rules):
        raise ValueError(f"rules must name distinct rules of {RULES}, got {rules}")
    if len(rules) > 1:
        if methods is None:
            raise ValueError(
                "a model of several candidate rules needs methods (its rows are merged into marks)"
            )
        features = (*features, *(f"{RULE_FEATURE}{r}" for r in rules[1:]))
    tables = {d: _rows_of_rules(t, rules) for d, t in tables.items()}
    if fp_confidence is not None and not 0.5 < fp_confidence < 1:
        raise ValueError(f"fp_confidence must be in (0.5, 1), got {fp_confidence}")
    cohort = _training_cohort(
        tables,
        truths,
        features=features,
        min_vertices=min_vertices,
        n_splits=n_splits,
        methods=methods,
        merge_mm=float(merge_mm) if methods is not None else None,
    )
    curve, inp = _cv_froc(
        cohort, list(range(len(features))), tables, truths, kind=kind, seed=seed, inputs=True
    )
    confident = None
    if fp_confidence is not None:
        confident = _confident_threshold(inp, fp_target=fp_target, confidence=fp_confidence, seed=seed)
    threshold, cv = _operating_point(curve, fp_target=fp_target, folds=cohort.folds, threshold=confident)
    cv["fp_confidence"] = fp_confidence
    abl = {}
    if ablation:
        abl = _ablation(cohort, tables, truths, features=features, fp_target=fp_target, kind=kind, seed=seed)
    est = _estimator(kind, seed).fit(cohort.Xf, cohort.y)
    training = {
        "n_datasets": len(tables),
        "n_patients": cohort.n_patients,
        "n_polyps": int(sum(len(ps) for ps in froc_inputs(tables, truths, score="n_vertices")["polyps"])),
        "n_candidates": int(len(cohort.y)),
        "n_positive": int(cohort.y.sum()),
        "fp_target": float(fp_target),
        "methods": methods,
        "rules": rules,
        "cv": cv,
        "feature_weights": _feature_weights(est, kind=kind, features=features),
        "ablation_without_group": abl,
    }
    model = _checked_export(
        est,
        cohort.Xf,
        kind=kind,
        features=features,
        transform=cohort.transform,
        fill=cohort.fill,
        threshold=threshold,
        min_vertices=min_vertices,
        training=training,
    )
    if methods is not None:
        model.update(methods=methods, merge_mm=float(merge_mm))
    model["rules"] = rules
    return model


def _rows_of_rules(table, rules):
    """The rows of a candidate table whose ``rule`` (absent or '': the paper's filter) is one of
    ``rules``; every per-row column is subset alike."""
    n = len(table["n_vertices"])
    rule = np.array([str(v or "paper") for v in table.get("rule", [""] * n)], dtype=object)
    keep = np.isin(rule, list(rules))
    if keep.all():
        return table
    out = {}
    for k, v in table.items():
        if isinstance(v, np.ndarray) and len(v) == n:
            out[k] = v[keep]
        elif isinstance(v, (list, tuple)) and len(v) == n:
            out[k] = [x for x, kept in zip(v, keep, strict=True) if kept]
        else:
            out[k] = v
    return out
