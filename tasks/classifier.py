"""Candidate classifier: a model stored as plain JSON and scored in numpy (issue 11).

A model is a JSON object (never a pickle: opening a model file must not execute code), made by
``ctc-cad train`` (``workflows/train.py``, scikit-learn) and read here without scikit-learn:

``format``
    ``"ctc-cad-classifier"``; ``version`` 1.
``kind``
    ``"logistic"`` (a StandardScaler and a LogisticRegression) or ``"gradient-boosting"`` (a
    scikit-learn GradientBoostingClassifier's trees).
``features``, ``transform``, ``fill``
    Feature names (columns of candidates.csv, :data:`tasks.features.FEATURES`), a transform per
    feature (``"none"`` or ``"log1p"``, applied first) and the value that replaces a missing
    (NaN) transformed feature (the training median).
``mean``, ``scale``, ``coef``, ``intercept`` (logistic)
    Standardisation and the linear model: score = expit(((x − mean) / scale) · coef + intercept).
``init``, ``learning_rate``, ``trees`` (gradient-boosting)
    Raw score = init + learning_rate · Σ tree(x); each tree is ``children_left``,
    ``children_right``, ``feature``, ``threshold``, ``value`` (scikit-learn's arrays; a node
    goes left when x[feature] ≤ threshold, compared in float32 as scikit-learn does).
``method`` (optional)
    The estimator whose candidates the model scores (``ctc-cad train --method``); absent: any.
``methods``, ``merge_mm`` (optional)
    A model of several estimators' candidates together (``ctc-cad train --method
    kernel,two-stage``): it scores the candidates of every estimator named, and candidates
    within ``merge_mm`` of a higher-scoring one (any of those estimators) are merged into its
    mark (:func:`merge_marks`), so a polyp found by any estimator can be detected and a spot
    counts once. Its features may include ``method=<name>`` (1 for that estimator's rows).
``rules`` (optional)
    The candidate rules whose rows it scores (``tasks.candidates.RULES``: ``"paper"``, the
    paper's filter, and ``"cap"``, the cap rule); absent: ``["paper"]``. Its features may
    include ``rule=<name>`` (1 for that rule's rows).
``threshold``
    The operating point on the score: ``detected`` = score ≥ threshold.
``min_vertices``
    Candidates smaller than this are not scored (score NaN, never detected).
``training``
    What the model was trained on and its cross-validated figures (informative only).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping

import numpy as np

from .candidates import RULES

__all__ = [
    "MODEL_FORMAT",
    "METHOD_FEATURE",
    "validate_model",
    "load_model",
    "feature_matrix",
    "predict_proba",
    "score_table",
    "merge_marks",
    "score_marks",
    "scores_method",
    "scores_row",
    "model_rules",
    "estimator_key",
    "RULE_FEATURE",
]

MODEL_FORMAT = "ctc-cad-classifier"
_TRANSFORMS = ("none", "log1p")
_KINDS = ("logistic", "gradient-boosting")
# a feature "method=<name>" is 1 on the rows of that estimator (models of several estimators)
METHOD_FEATURE = "method="
# a feature "rule=<name>" is 1 on the rows of that candidate rule (tasks.candidates.RULES)
RULE_FEATURE = "rule="


def estimator_key(name) -> tuple:
    """What an estimator computes, whatever it is called: ``two-stage`` and ``two-stage@5/3``
    are one estimator (``tasks.methods.parse_estimator`` without the name); a name that does
    not parse is its own key."""
    from dataclasses import astuple

    from .methods import parse_estimator

    try:
        return astuple(parse_estimator(str(name)))[1:]
    except ValueError:
        return (str(name),)


def _expit(x):
    # scipy.special.expit's formula, as scikit-learn's predict_proba uses it
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x))


def validate_model(model):
    """Check a model dict (see the module docstring); return it with numpy arrays.

    Raises
    ------
    ValueError
        Naming the first missing or inconsistent field.
    """
    if not isinstance(model, Mapping):
        raise ValueError("model must be a JSON object")
    if model.get("format") != MODEL_FORMAT or model.get("version") != 1:
        raise ValueError(f"not a {MODEL_FORMAT} version 1 model")
    kind = model.get("kind")
    if kind not in _KINDS:
        raise ValueError(f"model kind must be one of {_KINDS}, got {kind!r}")
    feats = list(model.get("features") or [])
    if not feats or not all(isinstance(f, str) for f in feats):
        raise ValueError("model features must be a non-empty list of names")
    m = dict(model)
    nf = len(feats)
    for key in ("transform", "fill"):
        if len(model.get(key) or []) != nf:
            raise ValueError(f"model {key!r} must have one entry per feature ({nf})")
    if set(model["transform"]) - set(_TRANSFORMS):
        raise ValueError(f"model transforms must be among {_TRANSFORMS}")
    m["fill"] = np.asarray(model["fill"], dtype=np.float64)
    if kind == "logistic":
        for key in ("mean", "scale", "coef"):
            a = np.asarray(model.get(key, []), dtype=np.float64)
            if a.shape != (nf,) or not np.all(np.isfinite(a)):
                raise ValueError(f"model {key!r} must be {nf} finite numbers")
            m[key] = a
        if np.any(m["scale"] <= 0):
            raise ValueError("model 'scale' must be positive")
        m["intercept"] = float(model.get("intercept", math.nan))
        if not math.isfinite(m["intercept"]):
            raise ValueError("model 'intercept' must be a finite number")
    else:
        trees = []
        for k, t in enumerate(model.get("trees") or []):
            arr = {
                "children_left": np.asarray(t["children_left"], dtype=np.int64),
                "children_right": np.asarray(t["children_right"], dtype=np.int64),
                "feature": np.asarray(t["feature"], dtype=np.int64),
                "threshold": np.asarray(t["threshold"], dtype=np.float64),
                "value": np.asarray(t["value"], dtype=np.float64).reshape(-1),
            }
            n = arr["feature"].size
            if any(a.shape != (n,) for a in arr.values()) or n == 0:
                raise ValueError(f"model tree {k}: arrays must have one entry per node")
            inner = arr["children_left"] >= 0
            if np.any(arr["feature"][inner] >= nf) or np.any(arr["children_left"] >= n):
                raise ValueError(f"model tree {k}: node indices out of range")
            trees.append(arr)
        if not trees:
            raise ValueError("a gradient-boosting model needs trees")
        m["trees"] = trees
        m["init"] = float(model["init"])
        m["learning_rate"] = float(model["learning_rate"])
    method = model.get("method")
    if method is not None and not isinstance(method, str):
        raise ValueError("model 'method' must be an estimator name")
    m["method"] = method
    methods = model.get("methods")
    if methods is not None:
        if not methods or not all(isinstance(e, str) and e for e in methods):
            raise ValueError("model 'methods' must be a non-empty list of estimator names")
        merge = float(model.get("merge_mm", math.nan))
        if not (math.isfinite(merge) and merge > 0):
            raise ValueError("model 'merge_mm' must be a positive number of mm")
        m["methods"], m["merge_mm"] = list(methods), merge
    rules = model.get("rules", ["paper"])  # a model from before the cap rule: the paper's rows
    if not rules or not isinstance(rules, list) or set(map(str, rules)) - set(RULES):
        raise ValueError(f"model 'rules' must be a non-empty list of {RULES}, got {rules!r}")
    m["rules"] = [str(r) for r in rules]
    m["threshold"] = float(model.get("threshold", 0.5))
    m["min_vertices"] = int(model.get("min_vertices", 1))
    return m


def load_model(text):
    """A validated model from its JSON text (``json.loads`` only: nothing is executed)."""
    try:
        obj = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"model is not valid JSON: {exc}") from None
    return validate_model(obj)


def feature_matrix(table, model):
    """The (C, F) model input of a candidate table: transformed, NaN replaced by ``fill``.

    Parameters
    ----------
    table : mapping of str -> (C,) array_like
        Must hold every one of the model's features (strings as in a CSV are converted; ''
        is NaN).
    model : dict
        From :func:`validate_model`.
    """
    cols = []
    for name, tr in zip(model["features"], model["transform"], strict=True):
        if name.startswith(METHOD_FEATURE):
            if "method" not in table:
                raise ValueError(f"candidate table has no 'method' column (feature {name!r})")
            want = estimator_key(name.removeprefix(METHOD_FEATURE))
            keys = {v: estimator_key(v) == want for v in set(map(str, table["method"]))}
            cols.append(np.array([keys[str(v)] for v in table["method"]], dtype=np.float64))
            continue
        if name.startswith(RULE_FEATURE):
            n_rows = len(next(iter(table.values()))) if table else 0
            rules = [str(v or "paper") for v in table.get("rule", [""] * n_rows)]
            want = name.removeprefix(RULE_FEATURE)
            cols.append(np.array([r == want for r in rules], dtype=np.float64))
            continue
        if name not in table:
            raise ValueError(f"candidate table has no feature {name!r}")
        col = np.array([math.nan if v in ("", None) else float(v) for v in table[name]], dtype=np.float64)
        if tr == "log1p":
            with np.errstate(invalid="ignore", divide="ignore"):
                col = np.log1p(np.maximum(col, 0.0))
        cols.append(col)
    X = np.stack(cols, axis=1) if cols and len(cols[0]) else np.empty((0, len(cols)))
    return np.where(np.isfinite(X), X, model["fill"][None, :])


def _tree_predict(tree, X32):
    node = np.zeros(len(X32), dtype=np.int64)
    left, right = tree["children_left"], tree["children_right"]
    feat, thr = tree["feature"], tree["threshold"]
    active = left[node] >= 0
    while active.any():  # depth of the tree iterations, all samples at once
        i = np.flatnonzero(active)
        n = node[i]
        go_left = X32[i, feat[n]] <= thr[n]
        node[i] = np.where(go_left, left[n], right[n])
        active = left[node] >= 0
    return tree["value"][node]


def predict_proba(model, X):
    """Probability of the polyp class for each row of a (C, F) :func:`feature_matrix`."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != len(model["features"]):
        raise ValueError(f"X must be (C, {len(model['features'])}), got {X.shape}")
    if model["kind"] == "logistic":
        z = ((X - model["mean"]) / model["scale"]) @ model["coef"] + model["intercept"]
        return _expit(z)
    X32 = X.astype(np.float32)  # scikit-learn's trees split float32 features
    raw = np.full(len(X), model["init"])
    for tree in model["trees"]:
        raw += model["learning_rate"] * _tree_predict(tree, X32)
    return _expit(raw)


def score_table(table, model):
    """``score`` (C,) and ``detected`` (C,) bool of a candidate table under a model.

    Candidates with fewer than the model's ``min_vertices`` are not scored (score NaN, an
    empty cell in candidates.csv; never kept in a FROC) and are not detected.
    """
    X = feature_matrix(table, model)
    s = predict_proba(model, X) if len(X) else np.empty(0)
    n = np.asarray([float(v) for v in table["n_vertices"]], dtype=np.float64)
    s = np.where(n >= model["min_vertices"], s, np.nan)
    return s, (s >= model["threshold"]) & (n >= model["min_vertices"])


def merge_marks(zyx, score, *, radius_mm: float) -> np.ndarray:
    """The mark each candidate belongs to: greedy non-maximum suppression by score.

    The highest-scoring candidate not yet merged opens a mark and takes every candidate not yet
    merged within ``radius_mm`` of its centroid; the next highest opens the next mark, and so
    on. Candidates with a NaN score belong to no mark.

    Parameters
    ----------
    zyx : (C, 3) array_like of float
        Candidate centroids in mm.
    score : (C,) array_like of float
        Higher is more polyp-like; NaN: not scored.
    radius_mm : float, keyword-only
        Candidates this close to a mark's first candidate join it.

    Returns
    -------
    mark : (C,) ndarray of int
        Index of the candidate that opened each candidate's mark (itself for a mark's first
        candidate), −1 for unscored candidates. Ties are broken by row order.
    """
    from scipy.spatial import cKDTree

    zyx = np.asarray(zyx, dtype=np.float64).reshape(-1, 3)
    score = np.asarray(score, dtype=np.float64).reshape(-1)
    if len(score) != len(zyx):
        raise ValueError(f"score has {len(score)} entries for {len(zyx)} candidates")
    if not (math.isfinite(radius_mm) and radius_mm >= 0):
        raise ValueError(f"radius_mm must be a non-negative number, got {radius_mm}")
    mark = np.full(len(score), -1, dtype=np.int64)
    ok = np.isfinite(score)
    if not ok.any():
        return mark
    tree = cKDTree(zyx[ok])
    idx = np.flatnonzero(ok)
    for i in idx[np.argsort(-score[ok], kind="stable")]:
        if mark[i] >= 0:
            continue
        near = idx[tree.query_ball_point(zyx[i], radius_mm)]
        mark[near[mark[near] < 0]] = i  # i itself is among them
    return mark


def scores_method(method, model) -> bool:
    """Whether ``model`` scores the candidates of estimator ``method`` (its ``methods``, else its
    ``method``, else any), by :func:`estimator_key`: ``two-stage`` also scores ``two-stage@5/3``."""
    names = model.get("methods") or ([model["method"]] if model.get("method") else None)
    if names is None:
        return True
    key = estimator_key(method)
    return any(estimator_key(m) == key for m in names)


def model_rules(model) -> list[str]:
    """The candidate rules a model scores (``rules``; a model without it: the paper's filter)."""
    return list(model.get("rules") or ["paper"])


def scores_row(method, rule, model) -> bool:
    """Whether ``model`` scores a candidates.csv row of estimator ``method`` and candidate rule
    ``rule`` ('' or None: the paper's filter): :func:`scores_method` and one of its rules."""
    return scores_method(method, model) and str(rule or "paper") in model_rules(model)


def score_marks(table, model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``score``, ``detected`` and ``mark`` (C,) of a dataset's candidates (every estimator's).

    Only rows of the model's estimators (``methods``, else ``method``, else all) and rules
    (:func:`model_rules`) with at least ``min_vertices`` vertices are scored. A model of
    several estimators merges them into marks (:func:`merge_marks` at ``merge_mm``);
    otherwise every scored candidate is its own mark.
    ``detected`` is true on a mark's first candidate when its score reaches the threshold, so
    the detected rows are the marks a reader sees, each once.

    Parameters
    ----------
    table : mapping of str -> (C,) array_like
        The model's features, ``n_vertices``, ``method``, ``rule`` (absent: every row is the
        paper's filter), and ``z, y, x`` (mm) for a model of several estimators.
    model : dict
        From :func:`validate_model`.

    Returns
    -------
    score : (C,) ndarray of float
        NaN where not scored.
    detected : (C,) ndarray of bool
        True on the first candidate of each mark whose score reaches the threshold.
    mark : (C,) ndarray of int
        Row of the first candidate of each candidate's mark (−1: not scored).
    """
    n = len(table["n_vertices"])
    score = np.full(n, np.nan)
    rows = np.flatnonzero(
        [
            scores_row(m, r, model)
            for m, r in zip(table.get("method", [""] * n), table.get("rule", [""] * n), strict=True)
        ]
    )
    if len(rows):
        wanted = {*model["features"], "n_vertices", "method", "rule"}
        sub = {k: [table[k][i] for i in rows] for k in wanted if k in table}
        score[rows] = score_table(sub, model)[0]
    if model.get("methods"):
        zyx = (
            np.stack([np.asarray([float(v) for v in table[c]]) for c in "zyx"], axis=1)
            if n
            else np.empty((0, 3))
        )
        mark = merge_marks(zyx, score, radius_mm=model["merge_mm"])
    else:
        mark = np.where(np.isfinite(score), np.arange(n), -1)
    first = mark == np.arange(n)
    return score, first & (score >= model["threshold"]), mark
