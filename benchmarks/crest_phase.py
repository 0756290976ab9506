"""The fold crests on 1.5 mm slices at every position of the fold against the slices (issue 10).

``phantom_accuracy.py`` puts the fold's mid-plane 0.31 mm from a slice. Here the fold is moved
along z in steps of ``--step`` mm over one slice period, and each position is scored as in
``phantom_accuracy.py`` (median |dH| over the crest vertices, mm^-1) for ``adaptive`` as it
runs (the crest ball on the coarsely sampled crests), with the crest patch alone
(``crest_ball=None``), with round patches (``crest=None, crest_ball=None``) and trimesh's ball
measure at 1.5 mm (``peers.py``; its best ball on these crests). Positions with fewer than 20 crest
vertices within 1 mm of the true crest are skipped (the 2 mm fold at 0.81 mm).

    python benchmarks/crest_phase.py [--phantoms fold,fold2] [--step 0.25]

Prints one line per position and the table of docs/curvature.md ("Slice phase"); about a minute.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import peers  # noqa: E402
import phantom_accuracy as pa  # noqa: E402

from ctc_cad.tasks.adaptive import adaptive_curvature  # noqa: E402
from ctc_cad.tasks.neighbourhood import mesh_adjacency  # noqa: E402
from ctc_cad.tasks.surface import mesh_vertex_normals  # noqa: E402

SLICE_MM = pa.GRIDS["aniso"][0]


def one_position(name: str, noise: float, shift_mm: float) -> dict | None:
    """Median |dH| of the four contenders with the fold moved by ``shift_mm`` along z."""
    base = pa.OFFSET.copy()
    try:
        pa.OFFSET = base + np.array([shift_mm, 0.0, 0.0])  # read by the phantom and its truth
        ph = pa.make_phantom(name, "aniso", noise)
        surf, seeds, truth = pa.surface_and_targets(ph)
    finally:
        pa.OFFSET = base
    if len(seeds) < 20:
        return None
    v, n, f = surf["verts"], surf["normals"], surf["faces"]
    ip, ix = mesh_adjacency(f, len(v))
    out = {}
    for label, kw in (
        ("default", {}),
        ("crest patch", {"crest_ball": None}),
        ("round patch", {"crest": None, "crest_ball": None}),
    ):
        est = adaptive_curvature(v, n, ip, ix, seeds=seeds, faces=f, **kw)
        out[label] = float(np.median(np.abs(est["H"] - truth["H"])))
    sign = np.sign(np.sum(mesh_vertex_normals(v, f) * n, axis=1))
    tm = peers.to_lumen(peers.trimesh_curvature(v, f, seeds, radius=1.5), sign[seeds])
    out["trimesh 1.5 mm"] = float(np.median(np.abs(tm["H"] - truth["H"])))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--phantoms", default="fold,fold2")
    ap.add_argument("--step", type=float, default=0.25, help="z shift step, mm")
    args = ap.parse_args(argv)
    if not 0.0 < args.step <= SLICE_MM:
        raise SystemExit(f"--step must be in (0, {SLICE_MM}] mm")
    shifts = np.arange(0.0, SLICE_MM - 1e-9, args.step)
    lines = [
        "| | round patch | crest patch | default (crest ball) | trimesh 1.5 mm | default ≤ trimesh |",
        "|---|---|---|---|---|---|",
    ]
    for name in args.phantoms.split(","):
        for noise in (pa.NOISE_HU, 0.0):
            rows = []
            for dz in shifts:
                r = one_position(name, noise, float(dz))
                where = f"mid-plane {(pa.OFFSET[0] + dz) % SLICE_MM:.2f} mm above a slice"
                print(f"{name} {noise:g} HU, {where}: " + ("too few crest vertices" if r is None else str(r)))
                if r is not None:
                    rows.append(r)
            if not rows:
                continue

            def cell(key, rows=rows):
                x = [r[key] for r in rows]
                return f"{np.median(x):.3f} ({min(x):.3f}–{max(x):.3f})"

            won = sum(peers._no_worse(r["default"], r["trimesh 1.5 mm"]) for r in rows)
            lines.append(
                f"| {name}, {noise:g} HU | {cell('round patch')} | {cell('crest patch')} | {cell('default')} "
                f"| {cell('trimesh 1.5 mm')} | {won} of {len(rows)} |"
            )
    print("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
