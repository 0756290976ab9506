"""``ctc-cad train``: run the workflow on training stores, fit the classifier, write it as JSON.

Ground truth comes from the stores (``attrs["ground_truth"]`` of the synthetic cohort) or from
a CSV of polyps (``--truth``), one row per polyp and dataset it is visible in::

    dataset_id,patient_id,polyp_id,z,y,x,diameter_mm
    case01_supine,case01,A,112.5,80.2,140.0,8

(centres in mm in the store's volume frame, (z, y, x); a polyp keeps its ``polyp_id`` in both
positions). A dataset of the CSV's is matched to a store by its ``dataset_id``; a dataset absent
from the CSV has no polyps. Candidates are matched to the truth here, so a CSV may replace the
synthetic truth a run already used.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import read_attrs

__all__ = [
    "read_truth_csv",
    "load_training_set",
    "train_command",
    "DEFAULT_TRAIN_METHODS",
    "DEFAULT_TRAIN_KIND",
    "DEFAULT_FP_CONFIDENCE",
]

_TRUTH_COLUMNS = ("dataset_id", "patient_id", "polyp_id", "z", "y", "x", "diameter_mm")
# the recipe of the shipped model (docs/classifier.md): kernel and two-stage candidates together,
# gradient boosting, operating point with 90 % confidence of <= fp_target FP per dataset
DEFAULT_TRAIN_METHODS = "kernel,two-stage"
DEFAULT_TRAIN_KIND = "gradient-boosting"
# the paper's filter and the cap rule (tasks.candidates: flat lesions, polyps on folds)
DEFAULT_TRAIN_RULES = ("paper", "cap")
DEFAULT_FP_CONFIDENCE = 0.9


def read_truth_csv(path) -> dict:
    """Ground truth per dataset from a polyp CSV (see the module docstring)."""
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in _TRUTH_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"truth CSV {path.name} lacks columns {missing}")
        truths: dict[str, dict] = {}
        for k, row in enumerate(reader, start=2):
            try:
                centre = [float(row[c]) for c in "zyx"]
                d = float(row["diameter_mm"])
            except ValueError:
                raise ValueError(f"truth CSV {path.name} line {k}: numbers expected") from None
            if not (all(math.isfinite(c) for c in centre) and d > 0):
                raise ValueError(
                    f"truth CSV {path.name} line {k}: finite centre and positive diameter needed"
                )
            t = truths.setdefault(row["dataset_id"], {"patient_id": row["patient_id"], "polyps": []})
            if t["patient_id"] != row["patient_id"]:
                raise ValueError(f"truth CSV {path.name} line {k}: dataset with two patient ids")
            t["polyps"].append({"polyp_id": row["polyp_id"], "centre_mm": centre, "diameter_mm": d})
    return truths


def load_training_set(results_dir, summary, method, *, truth=None, stores=None):
    """Candidate tables (every CSV column, numbers as float) and truths of a completed run.

    ``method`` is an estimator's name, or a sequence of names: their rows together (column
    ``method`` tells them apart), for a model of several estimators.

    ``stores`` maps dataset ids to their stores; summary.json records stores only relative to
    the inputs that named them (an absolute path may carry a patient's name), so without it
    those relative paths are taken from the current folder.
    """
    from ctc_cad.tasks.evaluation import match_candidates

    tables, truths = {}, {}
    for dataset_id, st in sorted(summary["datasets"].items()):
        if st["status"] not in ("complete", "skipped"):
            continue
        attrs = read_attrs((stores or {}).get(dataset_id, st["store"]))
        if truth is not None:
            gt = truth.get(dataset_id, {"patient_id": attrs.get("patient_id") or dataset_id, "polyps": []})
        else:
            g = attrs.get("ground_truth") or {}
            gt = {"patient_id": attrs.get("patient_id") or dataset_id, "polyps": g.get("polyps", [])}
        wanted = {method} if isinstance(method, str) else set(method)
        rows = [
            r for r in rs.read_csv(Path(results_dir) / dataset_id / rs.CANDIDATES) if r["method"] in wanted
        ]
        table: dict = {}
        for col in rs.CANDIDATE_COLUMNS:
            if col == "rule":  # absent (a results folder from before the cap rule): the paper's
                table[col] = np.array([r.get("rule") or "paper" for r in rows], dtype=object)
            elif rows and col not in rows[0]:  # a results folder from before the column existed
                table[col] = np.full(len(rows), np.nan)
            elif col in ("candidate_id", "method", "polyp_id", "fp_source", "mark"):
                table[col] = np.array([r[col] for r in rows], dtype=object)
            else:
                table[col] = np.array([float(r[col]) if r[col] != "" else np.nan for r in rows])
        zyx = np.stack([table[c] for c in "zyx"], axis=1) if rows else np.empty((0, 3))
        table["polyp_id"] = match_candidates(zyx, gt["polyps"])
        tables[dataset_id] = table
        truths[dataset_id] = {**gt, "position": attrs.get("position")}
    return tables, truths


def fit_detector(tables, truths, names, *, rules=DEFAULT_TRAIN_RULES, **fit_options) -> dict:
    """``tasks.training.fit_model`` on the candidates of the estimators ``names`` and the
    candidate ``rules``, as ``ctc-cad train`` fits them: several estimators or rules make one
    model whose candidates of one spot merge into marks; the model records which estimators it
    scores (``method`` for one, ``methods`` for several) and ``training["method"]``."""
    from ctc_cad.tasks.training import fit_model

    names, rules = list(names), tuple(rules)
    model = fit_model(
        tables,
        truths,
        methods=names if len(names) > 1 or len(rules) > 1 else None,
        rules=rules,
        **fit_options,
    )
    model["training"]["method"] = ",".join(names)
    if len(names) == 1:
        model["method"] = names[0]  # the candidates it scores (several: model["methods"])
    return model


def load_training_cohorts(results_dirs, method) -> tuple[dict, dict]:
    """:func:`load_training_set` of several finished results folders as one cohort. With more
    than one folder, datasets and patients are prefixed by the folder's name, so two cohorts'
    P001 (and their polyps P001-01) stay two patients. Store paths in each summary.json are
    read relative to the current folder, as in :func:`load_training_set`."""
    results_dirs = [Path(r) for r in results_dirs]
    tables: dict = {}
    truths: dict = {}
    for res in results_dirs:
        summary = json.loads((res / "summary.json").read_text())
        t, g = load_training_set(res, summary, method)
        pre = f"{res.name}:" if len(results_dirs) > 1 else ""
        tables.update({pre + d: v for d, v in t.items()})
        truths.update({pre + d: dict(v, patient_id=pre + str(v["patient_id"])) for d, v in g.items()})
    return tables, truths


def train_command(
    inputs,
    out,
    *,
    results=None,
    truth=None,
    method=DEFAULT_TRAIN_METHODS,
    kind=DEFAULT_TRAIN_KIND,
    fp_target=3.0,
    fp_confidence=DEFAULT_FP_CONFIDENCE,
    min_vertices=9,
    rules=DEFAULT_TRAIN_RULES,
    scheduler="threads",
    workers=None,
) -> str:
    """Run ``method`` on the stores (results reused when complete), fit, write ``out``.

    ``method`` names one estimator (the model scores its candidates) or several, comma
    separated (one model of their candidates together, merged into marks; the default, as the
    shipped model); ``rules`` the candidate rules trained on (``tasks.candidates.RULES``;
    default both, the paper's filter and the cap rule). ``fp_confidence`` (None: off) sets the operating point with a margin
    (``tasks.training.fit_model``). Returns a few lines describing the model (its
    cross-validated operating point and the features that weigh most).
    """
    from ctc_cad.tasks.methods import parse_methods

    from .cohort import run_cohort

    out = Path(out)
    if out.suffix != ".json":
        raise ValueError(f"--out must name a .json model file, got {out.name}")
    if fp_confidence is not None and not 0.5 < fp_confidence < 1:  # before the run, not after
        raise ValueError(f"--fp-confidence must be in (0.5, 1) or 0, got {fp_confidence}")
    from ctc_cad.tasks.candidates import RULES

    rules = tuple(rules)
    if not rules or set(rules) - set(RULES) or len(set(rules)) != len(rules):
        raise ValueError(f"--rules must name distinct rules of {', '.join(RULES)}, got {','.join(rules)!r}")
    estimators = parse_methods(method)
    names = [e.name for e in estimators]
    if len(set(names)) != len(names):
        raise ValueError(f"--method names an estimator twice: {method!r}")
    truth_map = read_truth_csv(truth) if truth is not None else None
    results = Path(results) if results is not None else out.with_name(out.stem + ".results")
    summary = run_cohort(
        inputs, results, methods=estimators, scheduler=scheduler, workers=workers, model=None
    )
    failed = [d for d, s in summary["datasets"].items() if s["status"] == "failed"]
    if failed:
        raise ValueError(f"{len(failed)} training dataset(s) failed: {', '.join(failed)}")
    stores = {
        str(read_attrs(s).get("dataset_id") or s.name.removesuffix(".zarr")): s
        for s in rs.find_stores(inputs)
    }
    tables, truths = load_training_set(results, summary, names, truth=truth_map, stores=stores)
    model = fit_detector(
        tables,
        truths,
        names,
        rules=rules,
        kind=kind,
        fp_target=fp_target,
        fp_confidence=fp_confidence,
        min_vertices=min_vertices,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    rs.write_json(out, model)
    tr = model["training"]
    op = tr["cv"]["operating_point"]
    top = ", ".join(f"{w['feature']} {w['weight']:+.2f}" for w in tr["feature_weights"][:5])
    lines = [
        f"model: {out} ({kind}, {tr['n_candidates']} candidates, {tr['n_positive']} on polyps, "
        f"{tr['n_patients']} patients)",
        f"cross-validated operating point: threshold {op['threshold']:.3f}, "
        f"{op['fp_per_dataset']:.2f} FP/dataset, sensitivity {op['sensitivity_all']:.3f} "
        f"(>= 6 mm {op['sensitivity_ge6mm']:.3f})",
        f"largest weights: {top}",
    ]
    print("\n".join(lines), file=sys.stderr)
    return str(out)
