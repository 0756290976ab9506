"""CPU seconds of a dataset's ``adaptive-psf`` chunks with and without the shared coarse cells.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        python benchmarks/shared_cells.py STORE.zarr [--method adaptive-psf] [--pairs 8]

"own cells": the split's halo covers the coarse cells' reach (``Estimator.radius_mm``) and
each chunk makes its own cells, as the workflow did before the sixteenth round of issue 10.
"shared": the halo covers the vertex level only (``Estimator.vertex_radius_mm``) and every
chunk reads the whole mesh's cells (``workflows.dataset._coarse_cells``, the ``cells-<id>``
task, timed on its own), as the workflow does now. The mesh task runs once, untimed; the two
forms alternate ``--pairs`` times after one warm-up pair (``time.process_time``, every chunk
of the dataset, each chunk's adjacency rebuilt per round as a fresh task would). Prints the
medians, the per-pair ratio and whether the two gave the same H and K bit for bit
(BENCHMARKS.md, "The adaptive chunks share the whole mesh's coarse cells").
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.methods import parse_methods
from ctc_cad.workflows import dataset as wd
from ctc_cad.workflows.schedulers import no_numpy_hugepages


def _chunks(surf, est, store, parts, cells):
    out = []
    for p in parts:
        p["mesh"].__dict__.pop("_adjacency", None)  # (a cache: built again, as by a new task)
        out.append(wd._curvature_chunk(p, est, store, cells))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--method", default="adaptive-psf")
    ap.add_argument("--pairs", type=int, default=8)
    args = ap.parse_args(argv)
    no_numpy_hugepages()  # as ctc-cad itself runs (workflows.schedulers)
    (est,) = parse_methods(args.method)
    if est.kind != "adaptive":
        raise SystemExit(f"{est.name} is not an adaptive estimator")
    surf = wd._mesh_surface(args.store)
    n = wd.chunks_for(args.store)
    wide = wd._split_surface(surf, n, est.radius_mm + wd.HALO_MARGIN_MM)
    small = wd._split_surface(surf, n, est.vertex_radius_mm + wd.HALO_MARGIN_MM)
    V = len(surf["verts"])
    for name, parts in (("own cells", wide), ("shared", small)):
        print(
            f"{name:9s}: {n} chunks hold {sum(len(p['vertex_ids']) for p in parts) / V:.2f}x the mesh's vertices"
        )
    cells = wd._coarse_cells(surf)
    forms = {"own cells": lambda: _chunks(surf, est, args.store, wide, None)}
    forms["shared"] = lambda: _chunks(surf, est, args.store, small, cells)
    results = {k: f() for k, f in forms.items()}  # the warm-up pair
    secs: dict = {"own cells": [], "shared": [], "cells task": []}
    for r in range(args.pairs):
        for k in forms if r % 2 == 0 else reversed(list(forms)):
            t = time.process_time()
            forms[k]()
            secs[k].append(time.process_time() - t)
        t = time.process_time()
        wd._coarse_cells(surf)
        secs["cells task"].append(time.process_time() - t)
    for k, v in secs.items():
        print(f"{k:10s} median {np.median(v):.3f} CPU s (min {min(v):.3f}, max {max(v):.3f})")
    ratio = np.array(secs["shared"]) / np.array(secs["own cells"])
    with_task = (np.array(secs["shared"]) + np.array(secs["cells task"])) / np.array(secs["own cells"])
    print(
        f"shared / own cells per pair: median {np.median(ratio):.3f} (min {ratio.min():.3f}, max {ratio.max():.3f})"
    )
    print(f"(shared + cells task) / own cells per pair: median {np.median(with_task):.3f}")
    merged = {
        k: meshchunks.merge_chunk_values(V, [c["own_ids"] for c in res], [c["values"] for c in res])
        for k, res in results.items()
    }
    same = all(
        np.array_equal(merged["own cells"][c], merged["shared"][c], equal_nan=True) for c in merged["shared"]
    )
    print("the same results bit for bit:", same)


if __name__ == "__main__":
    main()
