"""Recompute the candidates of a finished results folder with the current candidate rules, offline.

    python benchmarks/recompute_candidates.py RESULTS_DIR DATA_DIR OUT_DIR [--methods kernel,two-stage]
        [--workers 2]

For training and evaluating the classifier on results written before a change to the candidates
task (a new candidate rule, a new feature) without recomputing the mesh and the curvature: each
dataset's wall mesh (mesh.npz) and curvature (curvature.zarr) are read back and given to the
workflow's own candidates task (``workflows.dataset._dataset_candidates``: both rules, features,
ground-truth match) and, once both positions of a patient are done, its supine–prone step
(``workflows.dataset._match_candidates``, without a model). OUT_DIR receives a copy of
summary.json (store paths made absolute under DATA_DIR) and one candidates.csv per dataset:
what ``workflows.train.load_training_set``, ``benchmarks/classifier_fit.py`` and
``benchmarks/classifier_eval.py`` read. The curvature read back is the float64 written by the
run, so the rows equal those of a fresh run of the same code (tests/test_cap_rule.py does not
depend on this script; it is a tool for cohorts).
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ctc_cad.storage import results as rs
from ctc_cad.tasks.methods import parse_methods
from ctc_cad.workflows.classify import match_inputs, pair_datasets
from ctc_cad.workflows.dataset import _dataset_candidates, _match_candidates, candidate_boundary_mm


def _one(results: Path, store: str, dataset_id: str, methods: str) -> dict:
    estimators = parse_methods(methods)
    mesh = rs.load_mesh(results / dataset_id)
    cv = rs.read_curvature(results / dataset_id)
    merged = {
        e.name: {"values": {k: cv[k].sel(estimator=e.name).values for k in ("H", "K", "k1", "k2")}}
        for e in estimators
    }
    surf = {"verts": mesh["verts"], "faces": mesh["faces"], "normals": mesh["normals"]}
    return _dataset_candidates(
        store,
        surf,
        merged,
        estimators,
        dataset_id=dataset_id,
        boundary_mm=candidate_boundary_mm(estimators),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("data", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--methods", default="kernel,two-stage")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    summary = json.loads((args.results / "summary.json").read_text())
    done = {d: s for d, s in summary["datasets"].items() if s["status"] in ("complete", "skipped")}
    for s in done.values():
        s["store"] = str((args.data / s["store"]).resolve())
    cands, info = {}, {}
    with ProcessPoolExecutor(args.workers) as pool:
        futures = {
            d: pool.submit(_one, args.results, s["store"], d, args.methods) for d, s in sorted(done.items())
        }
        for d, f in futures.items():
            cands[d] = f.result()
            info[d] = (cands[d]["patient_id"] or d, cands[d]["position"])
            print(f"{d}: {len(cands[d]['rows'])} candidates", file=sys.stderr)
    pairs = pair_datasets(info)
    for d, c in cands.items():
        partner = cands.get(pairs.get(d, ""))
        inputs = match_inputs(partner["rows"], partner.get("centreline")) if partner else None
        rows = _match_candidates(c, inputs, None)["rows"]
        (args.out / d).mkdir(parents=True, exist_ok=True)
        rs.write_csv(args.out / d / rs.CANDIDATES, rs.CANDIDATE_COLUMNS, rows)
    rs.write_json(args.out / "summary.json", summary)
    print(f"{len(cands)} datasets, {len(pairs) // 2} patients paired", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
