"""Wall seconds of the graph's tasks after the mesh (split, sigma, chunks, merges) on the
threaded scheduler, for two methods in turn, in one process.

    python benchmarks/curvature_stage.py STORE.zarr [--methods kernel adaptive-psf] [--pairs 10]
        [--threads 2]

The mesh task (``workflows.dataset._mesh_surface``) runs once. Then each method's dataset
graph is built as ``ctc-cad run`` builds it (``workflows.dataset.dataset_graph``), its mesh
stage replaced by that surface, and its merge tasks computed on ``--threads`` threads
(``dask.threaded.get``), the two methods in turn after one warm-up pair (it loads the
compiled code). This is the part of a whole run that depends on the method, without the mesh
stage, the candidates, the writing and the report (the same for both, and most of a whole
run's noise): the per-pair ratio of its medians is the steadier measure of the critical path
the method adds (BENCHMARKS.md). Like ``ctc-cad`` itself, it runs without numpy's huge-page
advice (docs/workflow.md, "Memory pages").
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import dask
import numpy as np
from dask._task_spec import DataNode
from dask.core import get_dependencies
from dask.highlevelgraph import HighLevelGraph

from ctc_cad.tasks.methods import parse_methods
from ctc_cad.workflows import dataset as wd
from ctc_cad.workflows.schedulers import no_numpy_hugepages

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from method_cost import in_turn  # noqa: E402


def stage_graph(store: str, surf: dict, method: str, out: str):
    """The dataset graph's tasks up to the merges, its mesh stage replaced by ``surf``:
    (graph dict, merge keys)."""
    g = wd.dataset_graph(store, out, parse_methods(method), finish=False)
    targets = list(g["merged"].values())
    dsk = dict(HighLevelGraph.merge(*(t.__dask_graph__() for t in targets)))
    mesh = g["surf"].key
    up, todo = set(), [mesh]
    while todo:  # the mesh stage's tasks: everything the mesh task depends on
        for d in get_dependencies(dsk, todo.pop()):
            if d not in up:
                up.add(d)
                todo.append(d)
    for k in up:
        del dsk[k]
    dsk[mesh] = DataNode(mesh, surf)
    return dsk, [t.key for t in targets]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--methods", nargs=2, default=["kernel", "adaptive-psf"])
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    no_numpy_hugepages()
    surf = wd._mesh_surface(args.store)
    with tempfile.TemporaryDirectory() as tmp:
        graphs = {m: stage_graph(args.store, surf, m, f"{tmp}/{i}") for i, m in enumerate(args.methods)}

        def run(m: str) -> float:
            dsk, keys = graphs[m]
            t = time.perf_counter()
            res = dask.threaded.get(dsk, keys, num_workers=args.threads)
            dt = time.perf_counter() - t
            bad = [r for r in res if not (isinstance(r, dict) and "values" in r)]
            if bad:
                raise SystemExit(f"{m}: {bad[0]}")
            return dt

        times = in_turn(args.methods, args.pairs, run)
    a, b = (np.array(times[m]) for m in args.methods)
    print(f"{len(surf['verts'])} vertices, {wd.chunks_for(args.store)} chunks, {args.threads} threads")
    for m in args.methods:
        t = np.array(times[m])
        print(f"{m}: median {np.median(t):.3f} s (min {t.min():.3f}, max {t.max():.3f}, {len(t)} runs)")
    r = b / a
    print(
        f"{args.methods[1]} / {args.methods[0]} per pair: median {np.median(r):.3f} "
        f"(min {r.min():.3f}, max {r.max():.3f})"
    )


if __name__ == "__main__":
    main()
