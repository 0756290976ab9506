"""Fit the classifier on a finished results folder, as ``ctc-cad train`` does after its run.

    python benchmarks/classifier_fit.py RESULTS_DIR... --out MODEL.json [--method kernel,two-stage]
        [--rules paper,cap] [--kind gradient-boosting] [--fp-target 3] [--fp-confidence 0.9]
        [--folds 4] [--without GROUP] [--compare]

RESULTS_DIR is a ``ctc-cad run`` folder (or the output of ``benchmarks/classifier_matching.py``
or ``benchmarks/recompute_candidates.py``) of stores with ground truth; several make one
cohort (datasets and patients prefixed by the folder's name); its candidates.csv rows are labelled and fitted with
``tasks.training.fit_model`` (patient-level cross-validation, operating point on the
out-of-fold scores of this cohort only). ``--method`` with several estimators (comma separated)
trains one model of their candidates together, merged into marks. ``--compare`` prints the
cross-validated sensitivity at 1, 2, 3 and 4 FP/dataset of every method, of kernel + two-stage
and of all the folder's methods together, for each model kind, instead (the choice of the default
model), without writing a model.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ctc_cad.storage import results as rs
from ctc_cad.tasks.training import FEATURE_GROUPS, MODEL_FEATURES
from ctc_cad.workflows.train import (
    DEFAULT_FP_CONFIDENCE,
    DEFAULT_TRAIN_KIND,
    DEFAULT_TRAIN_METHODS,
    DEFAULT_TRAIN_RULES,
    fit_detector,
    load_training_cohorts,
)


def _fit(
    results, method, kind, fp_target, folds, ablation=True, without=(), fp_confidence=None, rules=("paper",)
):
    names = method.split(",")
    tables, truths = load_training_cohorts(results, names)
    drop = {f for g in without for f in FEATURE_GROUPS[g]}
    features = tuple(f for f in MODEL_FEATURES if f not in drop)
    return fit_detector(  # as ctc-cad train fits it
        tables,
        truths,
        names,
        rules=rules,
        kind=kind,
        fp_target=fp_target,
        fp_confidence=fp_confidence,
        n_splits=folds,
        ablation=ablation,
        features=features,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, nargs="+", help="one or several results folders: one cohort")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--method", default=DEFAULT_TRAIN_METHODS)
    ap.add_argument("--kind", default=DEFAULT_TRAIN_KIND)
    ap.add_argument("--rules", default=",".join(DEFAULT_TRAIN_RULES), help="candidate rules, comma separated")
    ap.add_argument("--fp-target", type=float, default=3.0)
    ap.add_argument("--fp-confidence", type=float, default=DEFAULT_FP_CONFIDENCE, help="0: no margin")
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--compare", action="store_true")
    ap.add_argument(
        "--without",
        action="append",
        default=[],
        choices=sorted(FEATURE_GROUPS),
        help="leave a feature group out",
    )
    args = ap.parse_args(argv)
    first = json.loads((args.results[0] / "summary.json").read_text())
    rules = tuple(r for r in args.rules.split(",") if r)
    if args.compare:
        single = [e["name"] for e in first["params"]["estimators"]]
        methods = [*single, "kernel,two-stage", ",".join(single)] if len(single) > 2 else single
        print("method                     kind               cv sens>=6mm at 1/2/3/4 FP   all at 1/2/3 FP")
        ranked = []
        for method in dict.fromkeys(methods):
            for kind in ("logistic", "gradient-boosting"):
                m = _fit(
                    args.results,
                    method,
                    kind,
                    args.fp_target,
                    args.folds,
                    ablation=False,
                    rules=rules,
                )
                cv = m["training"]["cv"]
                lv = cv["fp_levels"]
                g6 = [cv["sensitivity_ge6mm"][lv.index(x)] for x in (1.0, 2.0, 3.0, 4.0)]
                a = [cv["sensitivity_all"][lv.index(x)] for x in (1.0, 2.0, 3.0)]
                print(
                    f"{method:26s} {kind:18s} {g6[0]:.3f} {g6[1]:.3f} {g6[2]:.3f} {g6[3]:.3f}     "
                    f"{a[0]:.3f} {a[1]:.3f} {a[2]:.3f}"
                )
                # the choice: polyps >= 6 mm at the target, then at 2 and 1 FP, then all polyps
                ranked.append(((g6[2], g6[1], g6[0], a[2], a[1], a[0]), method, kind))
        best = max(ranked, key=lambda r: r[0])  # ties: the first listed (fewer methods, logistic)
        print(f"best by cross-validation: {best[1]} {best[2]}")
        return 0
    if args.out is None:
        ap.error("--out is required without --compare")
    model = _fit(
        args.results,
        args.method,
        args.kind,
        args.fp_target,
        args.folds,
        without=args.without,
        fp_confidence=args.fp_confidence or None,
        rules=rules,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rs.write_json(args.out, model)
    tr = model["training"]
    print(json.dumps({k: tr[k] for k in ("n_patients", "n_candidates", "n_positive", "cv")}, indent=1))
    print("weights:", ", ".join(f"{w['feature']} {w['weight']:+.2f}" for w in tr["feature_weights"][:8]))
    print("ablation (sensitivity >= 6 mm at the target without each group):")
    for g, a in tr["ablation_without_group"].items():
        low = " / ".join(f"{v:.3f}" for v in a["sensitivity_ge6mm_at_levels"])
        print(
            f"  {g:15s} {a['sensitivity_ge6mm_at_target']:.3f} (all {a['sensitivity_all_at_target']:.3f}); "
            f">= 6 mm at 1 / 2 FP {low}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
