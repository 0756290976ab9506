"""The candidates for the project's own estimator, side by side on the CT-like phantoms.

Every candidate sees the same mesh, normals and scored vertices as ``phantom_accuracy.py``
(1.5 x 0.7 x 0.7 mm and 0.7 mm iso grids, 20 HU noise by default). Candidates:

- the paper's ``two-stage`` and ``kernel``, and the height fits ``quadratic@3``, ``spline@3``;
- ``normal-fit@R``: the normal-field fit of ``tasks.adaptive`` at one fixed radius, with the
  CT-gradient normals (``ct``) or the mesh's own normals (``mesh``);
- ``adaptive`` variants: CT normals only, mesh normals only, no coarse cells (every patch on
  the vertices), the arc c = 0.5 and 1.2 instead of 0.8, and the default.

    python benchmarks/adaptive_candidates.py [--grids aniso,iso] [--noise 20] [--out docs/figures]

Writes ``adaptive_candidates.csv`` and prints the median relative error of H (%) per phantom
(median |dH| in mm^-1 on the fold crests, where the truth's H is the crest's).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import phantom_accuracy as pa  # noqa: E402

from ctc_cad.tasks.adaptive import adaptive_curvature, normal_fit_curvature, oriented_mesh_normals  # noqa: E402
from ctc_cad.tasks.neighbourhood import mesh_adjacency, pseudo_geodesic_neighbourhood  # noqa: E402
from ctc_cad.tasks.pipeline import estimate  # noqa: E402

PAPER = ("two-stage", "kernel", "quadratic@3", "spline@3")
FIXED = (("ct", 3.0), ("ct", 8.0), ("mesh", 3.0), ("mesh", 8.0))
ADAPTIVE = {
    "adaptive, CT normals only": {"faces": False},
    "adaptive, mesh normals only": {"blend": (1e-3, 2e-3)},
    "adaptive, no coarse cells": {"r_fine": 10.0},
    "adaptive, c = 0.5": {"c": 0.5},
    "adaptive, c = 1.2": {"c": 1.2},
    "adaptive (default)": {},
}


def candidates(ph):
    surf, seeds, truth = pa.surface_and_targets(ph)
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    out = {}
    for m in PAPER:
        out[m] = estimate(v, n, f, m, seeds=seeds, volume=surf["clean"], spacing=ph.spacing, origin=ph.origin)
    ip, ix = mesh_adjacency(f, len(v))
    mesh_n = oriented_mesh_normals(v, f, n)
    nb = pseudo_geodesic_neighbourhood(v, ip, ix, max(r for _, r in FIXED), seeds=seeds)
    for kind, r in FIXED:
        out[f"normal-fit@{r:g}, {kind} normals"] = normal_fit_curvature(
            v, n if kind == "ct" else mesh_n, nb, radius_mm=r, sigma_frac=0.75
        )
    for name, kw in ADAPTIVE.items():
        kw = dict(kw)
        faces = None if kw.pop("faces", True) is False else f
        out[name] = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=faces, **kw)
    return {k: pa.score(e, truth, iso_H=ph.iso_H) for k, e in out.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grids", default="aniso,iso")
    ap.add_argument("--noise", type=float, default=pa.NOISE_HU)
    ap.add_argument("--phantoms", default=",".join(pa.PHANTOMS))
    ap.add_argument("--out", default="docs/figures")
    args = ap.parse_args(argv)
    rows = []
    for grid in args.grids.split(","):
        for name in args.phantoms.split(","):
            res = candidates(pa.make_phantom(name, grid, args.noise))
            for method, sc in res.items():
                rows.append({"phantom": name, "grid": grid, "noise_hu": args.noise, "method": method, **sc})
            print(name, grid, "done", flush=True)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    keys = [
        "phantom",
        "grid",
        "noise_hu",
        "method",
        "n",
        "med_rel_H",
        "med_rel_H_iso",
        "med_dH",
        "bias_rel_H",
    ]
    keys += ["nan_frac", "polyp_like"]
    with open(Path(args.out) / "adaptive_candidates.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for grid in args.grids.split(","):
        phs = list(dict.fromkeys(r["phantom"] for r in rows if r["grid"] == grid))
        print(f"\n### {grid}, {args.noise:g} HU: median |dH|/|H| (%); fold crests: median |dH| (mm^-1)\n")
        print("| candidate | " + " | ".join(phs) + " |")
        print("|---|" + "---|" * len(phs))
        for m in methods:
            cells = []
            for p in phs:
                r = next(x for x in rows if x["grid"] == grid and x["phantom"] == p and x["method"] == m)
                cells.append(f"{r['med_dH']:.3f}" if p.startswith("fold") else f"{100 * r['med_rel_H']:.1f}")
            print(f"| {m} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
