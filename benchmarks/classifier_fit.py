"""Fit the classifier on a finished results folder, as ``ctc-cad train`` does after its run.

    python benchmarks/classifier_fit.py RESULTS_DIR --out MODEL.json [--method kernel]
        [--kind logistic] [--fp-target 3] [--folds 4] [--without GROUP] [--compare]

RESULTS_DIR is a ``ctc-cad run`` folder (or the output of ``benchmarks/classifier_matching.py``)
of stores with ground truth; its candidates.csv rows are labelled and fitted with
``tasks.training.fit_model`` (patient-level cross-validation, operating point on the
out-of-fold scores of this cohort only). ``--compare`` prints the cross-validated sensitivity
at 2, 3 and 4 FP/dataset of every method and model kind in the folder instead (the choice of
the default model), without writing a model.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ctc_cad.storage import results as rs
from ctc_cad.tasks.training import FEATURE_GROUPS, MODEL_FEATURES, fit_model
from ctc_cad.workflows.train import load_training_set


def _fit(results, summary, method, kind, fp_target, folds, ablation=True, without=()):
    tables, truths = load_training_set(results, summary, method)
    drop = {f for g in without for f in FEATURE_GROUPS[g]}
    features = tuple(f for f in MODEL_FEATURES if f not in drop)
    model = fit_model(
        tables, truths, kind=kind, fp_target=fp_target, n_splits=folds, ablation=ablation, features=features
    )
    model["method"] = model["training"]["method"] = method  # as ctc-cad train writes it
    return model


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--method", default="kernel")
    ap.add_argument("--kind", default="logistic")
    ap.add_argument("--fp-target", type=float, default=3.0)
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
    summary = json.loads((args.results / "summary.json").read_text())
    if args.compare:
        methods = summary["params"]["estimators"]
        print("method     kind               cv sens>=6mm at 2/3/4 FP   all at 2/3 FP   op FP")
        ranked = []
        for e in methods:
            for kind in ("logistic", "gradient-boosting"):
                m = _fit(args.results, summary, e["name"], kind, args.fp_target, args.folds, ablation=False)
                cv = m["training"]["cv"]
                lv = cv["fp_levels"]
                g6 = [cv["sensitivity_ge6mm"][lv.index(x)] for x in (2.0, 3.0, 4.0)]
                a = [cv["sensitivity_all"][lv.index(x)] for x in (2.0, 3.0)]
                print(
                    f"{e['name']:10s} {kind:18s} {g6[0]:.3f} {g6[1]:.3f} {g6[2]:.3f}          "
                    f"{a[0]:.3f} {a[1]:.3f}   {cv['operating_point']['fp_per_dataset']:.2f}"
                )
                # the choice: polyps >= 6 mm at the target, then all polyps there, then at 2 FP
                ranked.append(((g6[1], a[1], g6[0], a[0]), e["name"], kind))
        best = max(ranked, key=lambda r: r[0])
        print(f"best by cross-validation: {best[1]} {best[2]}")
        return 0
    if args.out is None:
        ap.error("--out is required without --compare")
    model = _fit(
        args.results, summary, args.method, args.kind, args.fp_target, args.folds, without=args.without
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rs.write_json(args.out, model)
    tr = model["training"]
    print(json.dumps({k: tr[k] for k in ("n_patients", "n_candidates", "n_positive", "cv")}, indent=1))
    print("weights:", ", ".join(f"{w['feature']} {w['weight']:+.2f}" for w in tr["feature_weights"][:8]))
    print("ablation (sensitivity >= 6 mm at the target without each group):")
    for g, a in tr["ablation_without_group"].items():
        print(f"  {g:15s} {a['sensitivity_ge6mm_at_target']:.3f} (all {a['sensitivity_all_at_target']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
