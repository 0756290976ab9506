"""The mesh stage on one store, blocked (the workflow's steps in one call), as the graph's slab
tasks on N threads (``--threads N``), or unblocked (prepare_surface).

Run each under ``/usr/bin/time -v`` for its peak RSS (BENCHMARKS.md, "Blocked mesh stage")::

    /usr/bin/time -v python benchmarks/mesh_stage.py STORE --save blocked.npz
    /usr/bin/time -v python benchmarks/mesh_stage.py STORE --threads 2 --save tasks.npz
    /usr/bin/time -v python benchmarks/mesh_stage.py STORE --unblocked --save unblocked.npz
    python benchmarks/mesh_stage.py --compare blocked.npz unblocked.npz

Prints one JSON line (vertices, seconds, lumen summary); ``--compare`` says whether the two
results are bitwise the same (vertices, faces, normals, colonic-content runs, lumen report).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def run(store: str, *, unblocked: bool, slab_slices: int | None, threads: int | None = None) -> dict:
    if threads:
        import dask

        from ctc_cad.storage.volume import read_attrs
        from ctc_cad.tasks import blockmesh
        from ctc_cad.workflows.dataset import _mesh_tasks

        if slab_slices:
            blockmesh.slab_slices_for = lambda shape, **kw: slab_slices  # the graph's plan
        task = _mesh_tasks(store, read_attrs(store)["shape"], "bench", None)[0]
        (surf,) = dask.compute(task, scheduler="threads", num_workers=threads)
        return surf
    if unblocked:
        from ctc_cad.storage.volume import read_attrs, read_region
        from ctc_cad.tasks.pipeline import prepare_surface

        attrs = read_attrs(store)
        surf = prepare_surface(read_region(store), spacing=attrs["spacing"], origin=attrs["origin"])
        return {**surf, "lumen": surf["lumen_report"]}
    from ctc_cad.workflows.dataset import _mesh_surface

    return _mesh_surface(store, slab_slices)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", nargs="?")
    ap.add_argument("--unblocked", action="store_true", help="prepare_surface on the whole volume")
    ap.add_argument("--slab-slices", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None, help="the graph's slab tasks on this many threads")
    ap.add_argument("--save", help="write the result to this .npz")
    ap.add_argument("--compare", nargs=2, metavar="NPZ", help="compare two saved results")
    args = ap.parse_args(argv)
    if args.compare:
        a, b = (np.load(p) for p in args.compare)
        same = {k: bool(np.array_equal(a[k], b[k])) for k in ("verts", "faces", "normals", "colonic_tagged")}
        same["lumen_report"] = str(a["lumen_report"]) == str(b["lumen_report"])
        print(json.dumps({"vertices": [len(a["verts"]), len(b["verts"])], "identical": same}))
        return 0 if all(same.values()) else 1
    if not args.store:
        ap.error("a store is needed (or --compare A B)")
    t0 = time.perf_counter()
    surf = run(args.store, unblocked=args.unblocked, slab_slices=args.slab_slices, threads=args.threads)
    seconds = time.perf_counter() - t0
    if args.save:
        keys = ("verts", "faces", "normals", "colonic_tagged")
        np.savez(args.save, **{k: surf[k] for k in keys}, lumen_report=json.dumps(surf["lumen"]))
    mode = (
        "unblocked" if args.unblocked else f"tasks on {args.threads} threads" if args.threads else "blocked"
    )
    info = {"mode": mode, "vertices": len(surf["verts"]), "seconds": round(seconds, 1)}
    print(json.dumps({**info, "lumen": surf["lumen"]["summary"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
