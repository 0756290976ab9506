"""CPU seconds of the split (``balanced_owner`` + ``split_mesh``) on a dataset's mesh, this
code against another version of ``tasks/meshchunks.py`` in the same process, in turn.

    python benchmarks/split_bench.py STORE.zarr --other OLD_MESHCHUNKS.py [--repeats 5]

The mesh task runs once, untimed; each version then cuts it into ``--chunks`` chunks with the
halo of ``--methods`` (default the default methods: the largest halo of a run), ``--repeats``
times after one warm-up, alternating, and the minimum and median ``time.process_time`` of each
are printed with their ratio; the two versions' owners and chunks are compared bit for bit.
(BENCHMARKS.md, "Planning and the split".) A file of an older commit is read with
``git show COMMIT:tasks/meshchunks.py > OLD_MESHCHUNKS.py``.
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import numpy as np

from ctc_cad.tasks import meshchunks
from ctc_cad.tasks.methods import DEFAULT_METHODS, parse_methods
from ctc_cad.workflows import dataset as wd


def _load(path):
    spec = importlib.util.spec_from_file_location("ctc_cad.tasks._meshchunks_other", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--other", required=True, help="another tasks/meshchunks.py to time beside this one")
    ap.add_argument("--chunks", type=int, default=None, help="default: the graph's count for the store")
    ap.add_argument("--methods", default=None)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    surf = wd._mesh_surface(args.store)
    verts, faces = surf["verts"], surf["faces"]
    ests = parse_methods(args.methods or DEFAULT_METHODS)
    halo = max(e.radius_mm for e in ests) + wd.HALO_MARGIN_MM
    n = wd.chunks_for(args.store) if args.chunks is None else args.chunks
    versions = {"this": meshchunks, "other": _load(args.other)}
    out, times = {}, {k: [] for k in versions}
    for rep in range(args.repeats + 1):
        for name, mod in versions.items():
            t = time.process_time()
            owner = mod.balanced_owner(verts, n)
            parts = mod.split_mesh(verts, faces, owner, n_chunks=n, halo_mm=halo)
            if rep:
                times[name].append(time.process_time() - t)
            out[name] = (owner, parts)
    (oa, pa), (ob, pb) = out["this"], out["other"]
    same = np.array_equal(oa, ob) and all(
        a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
        for a, b in zip(pa, pb, strict=True)
    )
    print(f"{len(verts)} vertices, {len(faces)} faces, {n} chunks, halo {halo:.1f} mm")
    for name, t in times.items():
        print(f"{name:6s} min {min(t):.3f} s, median {np.median(t):.3f} s")
    print(f"ratio of medians this/other {np.median(times['this']) / np.median(times['other']):.3f}")
    print("identical owners and chunks" if same else "THE CHUNKS DIFFER")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
