"""Markdown tables for docs/results.md from a cohort run's summary.json.

python benchmarks/paper_results.py RESULTS_DIR [--kernel kernel --two-stage two-stage@5/3]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ctc_cad.tasks.evaluation import fp_at_matched_sensitivity

CLASSES = ("small", "medium", "large", "mass")


def _row_at(m, i):
    cells = []
    for c in CLASSES:
        b = m["by_size"][c]
        cells.append(f"{b['found'][i]}/{b['total']}")
    return cells


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("results", type=Path)
    ap.add_argument("--kernel", default="kernel")
    ap.add_argument("--two-stage", dest="two", default="two-stage@5/3")
    a = ap.parse_args(argv)
    s = json.loads((a.results / "summary.json").read_text())
    methods = s["methods"]
    print(
        f"datasets: {s['n_datasets']} ({s['n_failed']} failed), wall time {s['wall_seconds'] / 60:.1f} min, "
        f"scheduler {s['scheduler']}\n"
    )
    print("False positives per dataset against the vertex-count threshold N (paper Fig. 8):\n")
    ns = next(iter(methods.values()))["n"]
    print("| method | " + " | ".join(f"N={n}" for n in ns) + " |")
    print("|---|" + "---|" * len(ns))
    for name, m in methods.items():
        print(f"| {name} | " + " | ".join(f"{v:.1f}" for v in m["fp_per_dataset"]) + " |")
    print("\nSensitivity (per polyp, either position) against N:\n")
    print("| method | " + " | ".join(f"N={n}" for n in ns) + " |")
    print("|---|" + "---|" * len(ns))
    for name, m in methods.items():
        print(f"| {name} | " + " | ".join(f"{100 * v:.1f}" for v in m["sensitivity"]) + " |")
    print("\nBy size class at N = 9 and N = 16:\n")
    print("| method | N | " + " | ".join(CLASSES) + " | all | sensitivity % | FP/dataset | FP/patient |")
    print("|---|---|" + "---|" * (len(CLASSES) + 4))
    for name, m in methods.items():
        for i in (0, len(ns) - 1):
            print(
                f"| {name} | {ns[i]} | "
                + " | ".join(_row_at(m, i))
                + f" | {m['found'][i]}/{m['total']} | {100 * m['sensitivity'][i]:.1f} | "
                f"{m['fp_per_dataset'][i]:.1f} | {m['fp_per_patient'][i]:.1f} |"
            )
    print("| paper, kernel | 13 | 3/5 | 10/12 | 14/15 | 20/21 | 47/53 | 88.7 | 33.5 | |")
    print("| paper, two-stage 5/3 | 16 | 3/5 | 10/12 | 14/15 | 20/21 | 47/53 | 88.7 | 18.6 | |")
    if a.kernel in methods and a.two in methods:
        try:
            r = fp_at_matched_sensitivity(methods[a.two], methods[a.kernel])
            print(f"\nAt matched sensitivity: {json.dumps(r, default=float)}")
        except Exception as exc:  # noqa: BLE001
            print(f"\n(matched sensitivity: {exc})")
    print("\nWhere the false positives land (N = 9 / N = 16, all datasets):\n")
    cats = sorted({c for m in methods.values() for c in m.get("fp_sources", {})})
    print("| method | " + " | ".join(cats) + " |")
    print("|---|" + "---|" * len(cats))
    for name, m in methods.items():
        src = m.get("fp_sources", {})
        print(
            f"| {name} | " + " | ".join(f"{src.get(c, [0])[0]} / {src.get(c, [0])[-1]}" for c in cats) + " |"
        )
    print("\nCompute time per stage, summed over datasets (s):\n")
    for k, v in sorted(s["timing_seconds"].items()):
        print(f"- {k}: {v:.0f}")


if __name__ == "__main__":
    main()
