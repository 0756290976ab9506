"""Add the supine–prone columns to a finished results folder, offline, as ``ctc-cad run`` does.

    python benchmarks/classifier_matching.py RESULTS_DIR DATA_DIR OUT_DIR

For a results folder written before the matching step existed: each dataset's centreline is
computed from its results' wall mesh (mesh.npz) with ``workflows.classify.centreline_of`` (what
the candidates task computes from the same mesh), datasets are paired by patient and position
(``pair_datasets``), and ``match_columns`` fills ``matched`` and ``match_distance_mm``.
OUT_DIR receives a copy of summary.json (store paths made absolute under DATA_DIR) and one
candidates.csv per dataset with every column of ``storage.results.CANDIDATE_COLUMNS``; that is
what ``workflows.train.load_training_set`` and ``benchmarks/classifier_eval.py`` read. Without
a summary.json (a run still going) the datasets already finished are taken.
Prints, per method, how often a candidate of >= 9 vertices is matched: polyps against the false
positives by source.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ctc_cad.storage import results as rs
from ctc_cad.workflows.classify import (
    MATCH_MIN_VERTICES,
    centreline_of,
    match_columns,
    match_inputs,
    pair_datasets,
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("data", type=Path)
    ap.add_argument("out", type=Path)
    args = ap.parse_args(argv)
    if (args.results / "summary.json").is_file():
        summary = json.loads((args.results / "summary.json").read_text())
    else:  # a run still going: the datasets it has finished (each folder written whole)
        recs = {p.parent.name: json.loads(p.read_text()) for p in args.results.glob("*/complete.json")}
        params = next(iter(recs.values()))["params"] if recs else {}
        summary = {
            "datasets": {d: {"status": "complete", "store": r["store"]} for d, r in recs.items()},
            "params": params,
            "partial": True,
        }
    done = {d: s for d, s in summary["datasets"].items() if s["status"] in ("complete", "skipped")}
    info, rows, inputs = {}, {}, {}
    for d in sorted(done):
        rec = json.loads((args.results / d / "complete.json").read_text())
        info[d] = (rec.get("patient_id") or d, rec.get("position"))
        rows[d] = rs.read_csv(args.results / d / rs.CANDIDATES)
        mesh = rs.load_mesh(args.results / d)
        inputs[d] = match_inputs(rows[d], centreline_of(mesh))
        if inputs[d]["centreline"] is None:
            print(f"{d}: no centreline", file=sys.stderr)
    pairs = pair_datasets(info)
    stats: dict = {}
    for d in sorted(done):
        partner = inputs.get(pairs.get(d, ""))
        for r, m in zip(rows[d], match_columns(rows[d], inputs[d], partner), strict=True):
            r.update(m)
            if m["matched"] == "" or int(float(r["n_vertices"])) < MATCH_MIN_VERTICES:
                continue
            kind = "polyp" if r["polyp_id"] else f"fp:{r['fp_source'] or '?'}"
            stats.setdefault(r["method"], {}).setdefault(kind, []).append(float(m["match_distance_mm"]))
        (args.out / d).mkdir(parents=True, exist_ok=True)
        rs.write_csv(args.out / d / rs.CANDIDATES, rs.CANDIDATE_COLUMNS, rows[d])
    for s in done.values():
        s["store"] = str((args.data / s["store"]).resolve())
    rs.write_json(args.out / "summary.json", summary)
    print(f"{len(done)} datasets, {len(pairs) // 2} patients paired")
    for method, by in sorted(stats.items()):
        for kind, dist in sorted(by.items(), key=lambda kv: (kv[0] != "polyp", kv[0])):
            dist = np.asarray(dist)
            print(
                f"{method:10s} {kind:16s} n={len(dist):4d} matched {np.mean(dist <= 15):.2f} "
                f"(<=10 mm {np.mean(dist <= 10):.2f}), median distance {np.median(dist):.1f} mm"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
