"""FROC of the paper's size filter and of a trained classifier on a held-out results folder.

    python benchmarks/classifier_eval.py RESULTS_DIR MODEL.json [--method METHOD] [--csv OUT.csv]

RESULTS_DIR is a ``ctc-cad run`` results folder of stores with ground truth (run with or without
``--model``: the candidates' features are scored here with the model, exactly as
``run --model`` does, so one held-out run serves several models; a model of several estimators
is scored on their candidates together and its FROC counts marks). Prints, for each score, the
sensitivity (all polyps and polyps >= 6 mm) at 1, 2, 3, 4, 6 and 8 false positives per dataset with
per-patient bootstrap 95 % intervals (2000 resamples, seed 0), and the model's operating point.
Several results folders make one cohort (their datasets and patients prefixed by the folder's
name, so two cohorts' P001 stay two patients).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ctc_cad.storage import results as rs
from ctc_cad.tasks.classifier import score_marks
from ctc_cad.tasks.evaluation import froc_bootstrap, froc_inputs, froc_thresholds
from ctc_cad.workflows.classify import read_model
from ctc_cad.workflows.train import load_training_cohorts

LEVELS = (1.0, 2.0, 3.0, 4.0, 6.0, 8.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path, nargs="+")
    ap.add_argument("model", type=str)
    ap.add_argument("--method", default=None, help="default: the model's own method")
    ap.add_argument("--csv", type=Path, default=None, help="write the table here too")
    args = ap.parse_args(argv)
    model = read_model(args.model)
    names = [args.method] if args.method else model.get("methods") or [model.get("method") or "kernel"]
    tables, truths = load_training_cohorts(args.results, names)
    scored = {}
    n_det = n_tp = 0
    for d, t in tables.items():
        s, det, mark = score_marks(t, model)
        first = mark == np.arange(len(s))  # a mark counts once: its first candidate
        stored = t["score"]
        if np.isfinite(stored).any() and not np.allclose(stored, s, equal_nan=True, rtol=0, atol=1e-9):
            print(f"warning: {d}: the run's scores are not this model's", file=sys.stderr)
        # the paper's filter: the first estimator's candidates of its rule, by size
        paper = np.array([str(r or "paper") == "paper" for r in t["rule"]], dtype=bool)
        nv = np.where((t["method"] == names[0]) & paper, t["n_vertices"], np.nan)
        scored[d] = {"score": np.where(first, s, np.nan), "n_vertices": nv, "polyp_id": t["polyp_id"]}
        n_det += int(det.sum())
        n_tp += int((det & (t["polyp_id"] != "")).sum())
    rows = []
    for score in ("n_vertices", "score"):
        inp = froc_inputs(scored, truths, score=score)
        r = froc_bootstrap(inp, thresholds=froc_thresholds(inp), fp_levels=LEVELS, seed=0)
        for group in ("all", "ge6mm"):
            a = r["at_fp"][group]
            for j, lev in enumerate(LEVELS):
                rows.append(
                    {
                        "score": score,
                        "polyps": group,
                        "fp_per_dataset_at_most": lev,
                        "sensitivity": float(a["sensitivity"][j]),
                        "ci_low": float(a["sensitivity_ci"][j, 0]),
                        "ci_high": float(a["sensitivity_ci"][j, 1]),
                        "fp_per_dataset": float(a["fp"][j]),
                    }
                )
    # the model's own operating point on this cohort
    inp = froc_inputs(scored, truths, score="score")
    r = froc_bootstrap(inp, thresholds=np.array([model["threshold"]]), fp_levels=[1e9], seed=0)
    c = r["curve"]
    n_patients = len(inp["patients"])
    print(f"{len(tables)} datasets, {n_patients} patients, {c['total']} polyps; methods {','.join(names)}")
    print(
        f"operating point (threshold {model['threshold']:.4f}): sensitivity {c['sensitivity'][0]:.3f} "
        f"[{c['sensitivity_ci'][0, 0]:.3f}, {c['sensitivity_ci'][0, 1]:.3f}], >= 6 mm "
        f"{c['by_size']['medium']['found'][0] + c['by_size']['large']['found'][0] + c['by_size']['mass']['found'][0]}"
        f"/{sum(c['by_size'][k]['total'] for k in ('medium', 'large', 'mass'))} "
        f"[{r['at_fp']['ge6mm']['sensitivity_ci'][0, 0]:.3f}, {r['at_fp']['ge6mm']['sensitivity_ci'][0, 1]:.3f}], "
        f"{c['fp_per_dataset'][0]:.2f} FP/dataset [{c['fp_per_dataset_ci'][0, 0]:.2f}, "
        f"{c['fp_per_dataset_ci'][0, 1]:.2f}]; {n_det} marks detected, {n_tp} on polyps"
    )
    print("| score | polyps | FP/dataset <= | sensitivity | 95 % CI | FP/dataset |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['score']} | {row['polyps']} | {row['fp_per_dataset_at_most']:g} | "
            f"{row['sensitivity']:.3f} | {row['ci_low']:.3f}–{row['ci_high']:.3f} | {row['fp_per_dataset']:.2f} |"
        )
    if args.csv:
        rs.write_csv(args.csv, list(rows[0]), rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
