"""CPU seconds of the per-chunk set-up of ``adaptive`` / ``adaptive-psf``, summed over a dataset's chunks.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        python benchmarks/chunk_setup.py STORE.zarr [--method adaptive-psf] [--repeats 5]

A chunk's submesh holds its own vertices and the halo the estimator reads when it makes its
own coarse cells (``Estimator.radius_mm``: about 2.6 times the own vertices for
``adaptive-psf`` on a paper-scale colon, 16 chunks; the workflow now shares the whole mesh's
cells and needs 1.6 times, ``benchmarks/shared_cells.py``), and four steps run on the
whole submesh before any seed is fitted: the vertex adjacency, the checked and ordered graph
(``tasks.neighbourhood.prepare_graph``), the oriented mesh normals and the coarse cells
(``tasks.adaptive._coarse_cells``). The mesh task runs once, untimed; then each step on every
chunk, ``--repeats`` times after one warm-up; the minimum over the repeats of each step's sum
over the chunks (``time.process_time``) is printed. The script calls only functions that
earlier versions have too, so the same file run at an older commit times the older code
(BENCHMARKS.md, "Curvature: the coarse cells compiled").
"""

from __future__ import annotations

import argparse
import time

from ctc_cad.tasks import adaptive as ad
from ctc_cad.tasks.methods import parse_methods
from ctc_cad.tasks.neighbourhood import mesh_adjacency, prepare_graph
from ctc_cad.workflows import dataset as wd
from ctc_cad.workflows.schedulers import no_numpy_hugepages


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--method", default="adaptive-psf")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    no_numpy_hugepages()  # as ctc-cad itself runs (workflows.schedulers)
    (est,) = parse_methods(args.method)
    cell_mm = ad.ADAPTIVE_DEFAULTS["cell_mm"]
    surf = wd._mesh_surface(args.store)
    halo = est.radius_mm + wd.HALO_MARGIN_MM
    parts = wd._split_surface(surf, wd.chunks_for(args.store), halo)
    meshes = [p["mesh"] for p in parts if len(p["own"])]
    adj = [mesh_adjacency(m.faces, m.n_vertices) for m in meshes]
    graphs = [prepare_graph(m.verts, *a) for m, a in zip(meshes, adj, strict=True)]
    normals = [ad.oriented_mesh_normals(m.verts, m.faces, m.normals) for m in meshes]
    steps = {
        "adjacency": lambda i: mesh_adjacency(meshes[i].faces, meshes[i].n_vertices),
        "prepare_graph": lambda i: prepare_graph(meshes[i].verts, *adj[i]),
        "oriented normals": lambda i: ad.oriented_mesh_normals(
            meshes[i].verts, meshes[i].faces, meshes[i].normals
        ),
        "coarse cells": lambda i: ad._coarse_cells(
            meshes[i].verts, graphs[i].parts[1], graphs[i].parts[2], normals[i], meshes[i].normals, cell_mm
        ),
    }
    n_sub = sum(m.n_vertices for m in meshes)
    print(
        f"{len(meshes)} chunks, {n_sub} submesh vertices for {len(surf['verts'])} own ({n_sub / len(surf['verts']):.2f}x)"
    )
    total = 0.0
    for name, step in steps.items():
        best = float("inf")
        for r in range(args.repeats + 1):
            c = time.process_time()
            for i in range(len(meshes)):
                step(i)
            if r:  # the first round fills numba's cache and warms the memory
                best = min(best, time.process_time() - c)
        total += best
        print(f"{name:18s} {best:7.3f} s")
    print(f"{'total':18s} {total:7.3f} s")


if __name__ == "__main__":
    main()
