"""Fold crests across slice grids, fold thicknesses and slice phases (issue 10, the crest ball).

``phantom_accuracy.py`` scores each fold on one grid and one position against the slices. Here
the folds of 2, 2.5, 3 and 4 mm (crest radius 1-2 mm) are meshed on six grids, from 0.7 mm
isotropic to 2 mm slices of 0.8 mm pixels, each at six positions over one slice period, with
and without 20 HU noise. Per case the median over positions of the median |dH| over the
crest vertices (mm^-1):

- ``default``: ``adaptive-psf`` as it runs (its PSF sigma measured from each volume);
- ``fit only``: the same with ``crest_ball=None`` (the normal fits everywhere: the default
  before the crest ball);
- ``trimesh (best)``: trimesh's ball measure at the best of 1.25, 1.5, 1.75 and 2 mm for the
  case (an oracle choice; the ``peers`` extra).

    python benchmarks/crest_grids.py [--out docs/figures] [--from-csv]

Writes ``crest_grids.csv`` (one row per case, position and contender) and prints the table of
docs/curvature.md ("The crest ball"); about 10 minutes.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import peers  # noqa: E402
import phantom_accuracy as pa  # noqa: E402

from ctc_cad.tasks.adaptive import adaptive_curvature  # noqa: E402
from ctc_cad.tasks.neighbourhood import mesh_adjacency  # noqa: E402
from ctc_cad.tasks.pipeline import estimate  # noqa: E402
from ctc_cad.tasks.surface import mesh_vertex_normals  # noqa: E402

GRIDS = {
    "0.7 iso": (0.7, 0.7, 0.7),
    "1.0 x 0.75": (1.0, 0.75, 0.75),
    "1.25 x 0.7": (1.25, 0.7, 0.7),
    "1.5 x 0.7": (1.5, 0.7, 0.7),
    "1.5 x 0.85": (1.5, 0.85, 0.85),
    "2.0 x 0.8": (2.0, 0.8, 0.8),
}
FOLDS = ("fold2", "fold", "fold3", "fold4")  # 2, 2.5, 3, 4 mm thick
BALLS = (1.25, 1.5, 1.75, 2.0)
N_PHASES = 6


def one_case(name: str, grid: tuple, noise: float, shift_mm: float, *, with_peer: bool) -> dict | None:
    base = pa.OFFSET.copy()
    try:
        pa.OFFSET = base + np.array([shift_mm, 0.0, 0.0])  # read by the phantom and its truth
        ph = pa.make_phantom(name, grid, noise)
        surf, seeds, truth = pa.surface_and_targets(ph)
    finally:
        pa.OFFSET = base
    if len(seeds) < 20:  # (a thin fold between two slices: no crest vertex near the crest)
        return None
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    out = {}
    kw = {"seeds": seeds, "volume": surf["clean"], "spacing": ph.spacing, "origin": ph.origin}
    default = estimate(v, n, f, "adaptive-psf", **kw)
    out["default"], sigma = default["H"], float(default["psf_sigma"][0])
    ip, ix = mesh_adjacency(f, len(v))
    out["fit only"] = adaptive_curvature(
        v, n, ip, ix, seeds=seeds, faces=f, psf_sigma=sigma, crest_ball=None
    )["H"]
    if with_peer:
        sign = np.sign(np.sum(mesh_vertex_normals(v, f) * n, axis=1))
        for b in BALLS:
            out[f"trimesh {b:g}"] = peers.to_lumen(
                peers.trimesh_curvature(v, f, seeds, radius=b), sign[seeds]
            )["H"]
    return {k: float(np.median(np.abs(h - truth["H"]))) for k, h in out.items()}


def run(with_peer: bool) -> list[dict]:
    rows = []
    for label, grid in GRIDS.items():
        for name in FOLDS:
            for noise in (pa.NOISE_HU, 0.0):
                for k in range(N_PHASES):
                    dz = k * grid[0] / N_PHASES
                    r = one_case(name, grid, noise, dz, with_peer=with_peer)
                    if r is None:
                        continue
                    for who, err in r.items():
                        rows.append(
                            {
                                "grid": label,
                                "phantom": name,
                                "noise_hu": noise,
                                "shift_mm": dz,
                                "who": who,
                                "med_dH": err,
                            }
                        )
                print(f"{label} {name} {noise:g} HU", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    def med(sel):
        # per position the value, then the median over positions
        return float(np.median([r["med_dH"] for r in sel])) if sel else np.nan

    lines = [
        "| grid (slice x pixel, mm) | fold | noise | default | fit only | trimesh (best ball) | default ≤ trimesh? |",
        "|---|---|---|---|---|---|---|",
    ]
    won = total = 0
    for label in GRIDS:
        for name in FOLDS:
            for noise in (pa.NOISE_HU, 0.0):
                sel = [
                    r
                    for r in rows
                    if r["grid"] == label and r["phantom"] == name and float(r["noise_hu"]) == noise
                ]
                if not sel:
                    continue
                d = med([r for r in sel if r["who"] == "default"])
                o = med([r for r in sel if r["who"] == "fit only"])
                peer = {b: med([r for r in sel if r["who"] == f"trimesh {b:g}"]) for b in BALLS}
                best = min(peer, key=lambda b: peer[b]) if any(np.isfinite(list(peer.values()))) else None
                tm = f"{peer[best]:.3f} ({best:g} mm)" if best is not None else "–"
                ok = "" if best is None else ("yes" if peers._no_worse(d, peer[best]) else "**no**")
                won += ok == "yes"
                total += best is not None
                thick = {"fold2": "2", "fold": "2.5", "fold3": "3", "fold4": "4"}[name]
                lines.append(f"| {label} | {thick} mm | {noise:g} | **{d:.3f}** | {o:.3f} | {tm} | {ok} |")
    lines.append(f"\ndefault no worse than trimesh's best ball in {won} of {total} cases")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/figures")
    ap.add_argument("--from-csv", action="store_true")
    ap.add_argument("--no-peer", action="store_true", help="without trimesh (ours only)")
    args = ap.parse_args(argv)
    path = Path(args.out) / "crest_grids.csv"
    if args.from_csv:
        with open(path, newline="") as fh:
            rows = [{**r, "med_dH": float(r["med_dH"])} for r in csv.DictReader(fh)]
    else:
        rows = run(not args.no_peer)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    print(table(rows))


if __name__ == "__main__":
    main()
