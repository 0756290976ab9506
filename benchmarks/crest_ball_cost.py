"""What the crest ball costs and changes on a dataset's ``adaptive-psf`` chunks.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        python benchmarks/crest_ball_cost.py STORE.zarr [--pairs 6]

"crest ball": the chunks as the workflow runs them. "fit only": the same with
``ADAPTIVE_DEFAULTS["crest_ball"] = None`` (the normal fits on every crest, as before the
seventeenth round of issue 10). The mesh task, the split and the coarse cells run once,
untimed; the two forms alternate ``--pairs`` times after one warm-up pair
(``time.process_time``, every chunk, each chunk's adjacency rebuilt per round as a fresh task
would). Prints the medians and the per-pair ratio, how many vertices the ball measured, and,
with the dataset's PSF sigma applied, how many vertices' H changed and by how much
(BENCHMARKS.md and docs/curvature.md, "The crest ball").
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ctc_cad.tasks import adaptive as A
from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.methods import parse_methods
from ctc_cad.tasks.pipeline import with_sigma
from ctc_cad.workflows import dataset as wd
from ctc_cad.workflows.schedulers import no_numpy_hugepages


def _chunks(est, store, parts, cells, ball):
    saved = A.ADAPTIVE_DEFAULTS["crest_ball"]
    A.ADAPTIVE_DEFAULTS["crest_ball"] = ball
    try:
        out = []
        for p in parts:
            p["mesh"].__dict__.pop("_adjacency", None)  # (a cache: built again, as by a new task)
            out.append(wd._curvature_chunk(p, est, store, cells))
        return out
    finally:
        A.ADAPTIVE_DEFAULTS["crest_ball"] = saved


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--pairs", type=int, default=6)
    args = ap.parse_args(argv)
    no_numpy_hugepages()  # as ctc-cad itself runs (workflows.schedulers)
    (est,) = parse_methods("adaptive-psf")
    surf = wd._mesh_surface(args.store)
    parts = wd._split_surface(surf, wd.chunks_for(args.store), est.vertex_radius_mm + wd.HALO_MARGIN_MM)
    cells = wd._coarse_cells(surf)
    ball = A.ADAPTIVE_DEFAULTS["crest_ball"]
    forms = {
        "crest ball": lambda: _chunks(est, args.store, parts, cells, ball),
        "fit only": lambda: _chunks(est, args.store, parts, cells, None),
    }
    results = {k: f() for k, f in forms.items()}  # the warm-up pair
    secs: dict = {k: [] for k in forms}
    for r in range(args.pairs):
        for k in forms if r % 2 == 0 else reversed(list(forms)):
            t = time.process_time()
            forms[k]()
            secs[k].append(time.process_time() - t)
    for k, v in secs.items():
        print(f"{k:10s} median {np.median(v):.3f} CPU s (min {min(v):.3f}, max {max(v):.3f})")
    ratio = np.array(secs["crest ball"]) / np.array(secs["fit only"])
    print(
        f"crest ball / fit only per pair: median {np.median(ratio):.3f} (min {ratio.min():.3f}, max {ratio.max():.3f})"
    )
    V = len(surf["verts"])
    merged = {
        k: meshchunks.merge_chunk_values(V, [c["own_ids"] for c in res], [c["values"] for c in res])
        for k, res in results.items()
    }
    by_ball = merged["crest ball"]["as_measured"] > 0
    print(f"vertices measured by the ball: {int(by_ball.sum())} of {V} ({100 * by_ball.mean():.3f} %)")
    sigma = wd._psf_sigma(args.store, surf)["sigma_mm"]
    H = {k: np.asarray(with_sigma(est, m, sigma)["H"]) for k, m in merged.items()}
    d = np.abs(H["crest ball"] - H["fit only"])
    changed = d > 1e-12
    print(
        f"PSF sigma {sigma:.3f} mm; H changed at {int(changed.sum())} vertices ({100 * changed.mean():.3f} %)"
    )
    if by_ball.any():
        rel = d[by_ball] / np.abs(H["fit only"][by_ball])
        print(
            f"  on the ball's vertices: median |dH| {np.median(d[by_ball]):.4f} mm^-1 "
            f"({100 * np.median(rel):.1f} % of H); median H {np.median(H['fit only'][by_ball]):.3f} -> "
            f"{np.median(H['crest ball'][by_ball]):.3f} mm^-1"
        )
    others = changed & ~by_ball
    if others.any():
        rel = d[others] / np.abs(H["fit only"][others])
        print(
            f"  elsewhere (PSF Hessian discs reaching a ball vertex): {int(others.sum())}, median |dH| "
            f"{np.median(d[others]):.2e} mm^-1 ({100 * np.median(rel):.2f} % of H), max {d[others].max():.2e}"
        )


if __name__ == "__main__":
    main()
