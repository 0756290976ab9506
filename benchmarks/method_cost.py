"""CPU seconds of the tasks of ``ctc-cad run`` that depend on the curvature method, for two
methods in turn, in one process, one thread.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        python benchmarks/method_cost.py STORE.zarr [--methods kernel adaptive-psf] [--repeats 3]

The mesh task (``workflows.dataset._mesh_surface``) runs once, untimed: it does not depend on
the method. Then, for each method in turn and ``--repeats`` times after one warm-up round, the
workflow's own task functions on that mesh: the split (``_split_surface``, with the method's
halo), the PSF sigma (``_psf_sigma``, ``adaptive-psf`` only), every curvature chunk and the
merge (``_curvature_chunk``, ``_merge_curvature``) and the candidates (``_dataset_candidates``).
Medians of ``time.process_time`` (the zarr reader's threads included) are printed. A whole CLI
run adds the same mesh stage, writing and report to either method, so the difference between
the two totals is what separates their whole runs (BENCHMARKS.md).
Like ``ctc-cad`` itself, it runs without numpy's huge-page advice
(docs/workflow.md, "Memory pages").
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ctc_cad.tasks.methods import parse_methods
from ctc_cad.workflows import dataset as wd
from ctc_cad.workflows.schedulers import no_numpy_hugepages


def task_seconds(store: str, surf: dict, method: str) -> dict:
    """CPU seconds of each method-dependent task of one dataset."""
    ests = parse_methods(method)
    t: dict = {}
    c = time.process_time()
    halo = max(e.radius_mm for e in ests) + wd.HALO_MARGIN_MM
    parts = wd._split_surface(surf, wd.chunks_for(store), halo)
    t["split"] = time.process_time() - c
    c = time.process_time()
    psf = wd._psf_sigma(store, surf) if any(getattr(e, "psf", False) for e in ests) else None
    t["psf"] = time.process_time() - c
    c = time.process_time()
    merged = {}
    for est in ests:
        chunks = [wd._curvature_chunk(p, est, store) for p in parts]
        merged[est.name] = wd._merge_curvature(surf, chunks, est, psf if getattr(est, "psf", False) else None)
    t["curvature"] = time.process_time() - c
    c = time.process_time()
    bound = wd.candidate_boundary_mm(ests)
    wd._dataset_candidates(store, surf, merged, ests, dataset_id="bench", boundary_mm=bound)
    t["candidates"] = time.process_time() - c
    t["total"] = sum(t.values())
    return t


def in_turn(methods, rounds: int, run) -> dict:
    """``run(method)`` for each method in turn, ``rounds`` times after one warm-up round (it
    fills numba's cache and the page cache): the results per method, in order."""
    out: dict = {m: [] for m in methods}
    for k in range(rounds + 1):
        for m in methods:
            t = run(m)
            if k:
                out[m].append(t)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--methods", nargs=2, default=["kernel", "adaptive-psf"])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    no_numpy_hugepages()  # as ctc-cad itself runs (workflows.schedulers)
    surf = wd._mesh_surface(args.store)
    rows = in_turn(args.methods, args.repeats, lambda m: task_seconds(args.store, surf, m))
    print(f"{len(surf['verts'])} vertices, {wd.chunks_for(args.store)} chunks")
    for m, runs in rows.items():
        med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        print(f"{m}: " + ", ".join(f"{k} {v:.2f}" for k, v in med.items()) + " CPU s (medians)")


if __name__ == "__main__":
    main()
