"""CPU seconds of every task of whole ``ctc-cad run`` processes, for two methods in turn.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \\
        python benchmarks/task_cpu.py STORE.zarr [--methods kernel adaptive] [--pairs 5]

Each run is a fresh ``python -m ctc_cad.workflows.cli run STORE --scheduler synchronous``
child process (its start-up, imports and compiled-code loading included), the two methods
in turn, one warm-up pair first. Inside the child a dask callback reads the process's
user + system time (every thread: the zarr readers' too) before and after each task, so each
task's CPU is its own; "outside" is the rest of the process (start-up, graph building, the
cohort report). The medians over the pairs are printed per task prefix. Whole-process CPU on
this machine moves by several per cent from run to run, mostly in the mesh stage, which does
not depend on the method; the tasks after it (every prefix but ``mesh``: split, psf (the
sigma task), curvature, merge, candidates, finish, and the cohort's small match tasks)
compared side by side are the steadier measure (BENCHMARKS.md). A run that fails stops the
benchmark with its error output.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from method_cost import in_turn  # noqa: E402

CHILD = r"""
import json, resource, sys
from collections import defaultdict
from dask.callbacks import Callback
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
acc, start = defaultdict(float), {}
class Timer(Callback):
    def _pretask(self, key, dsk, state):
        start[key] = cpu()
    def _posttask(self, key, result, dsk, state, id):
        name = str(key[0] if isinstance(key, tuple) else key).split("-")[0]
        acc[name] += cpu() - start.pop(key)
from ctc_cad.workflows.cli import main
with Timer():
    try:
        rc = main(sys.argv[2:])
    except SystemExit as exc:
        rc = exc.code
if rc:
    sys.exit(rc)  # a failed run is not timed
acc["outside"] = cpu() - sum(acc.values())
acc["total"] = cpu()
json.dump(dict(acc), open(sys.argv[1], "w"))
"""


def one_run(store: str, method: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "timing.json")
        cmd = [sys.executable, "-c", CHILD, out, "-q", "run", store, "--out", os.path.join(tmp, "res")]
        cmd += ["--methods", method, "--scheduler", "synchronous", "--model", "none"]
        done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if done.returncode:
            raise SystemExit(f"ctc-cad run --methods {method} failed ({done.returncode}):\n{done.stderr}")
        with open(out) as fh:
            return json.load(fh)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--methods", nargs=2, default=["kernel", "adaptive"])
    ap.add_argument("--pairs", type=int, default=5)
    args = ap.parse_args(argv)
    if args.pairs < 1:
        ap.error("--pairs must be at least 1")
    runs = in_turn(args.methods, args.pairs, lambda m: one_run(args.store, m))
    keys = sorted({k for r in runs.values() for t in r for k in t}, key=lambda k: (k == "total", k))
    a, b = args.methods
    print(f"CPU s, medians of {args.pairs} pairs (whole processes, {a} and {b} in turn)")
    print(f"{'task':12s} {a:>14s} {b:>14s}")
    for key in keys:
        va, vb = (float(np.median([t.get(key, 0.0) for t in runs[m]])) for m in (a, b))
        print(f"{key:12s} {va:14.2f} {vb:14.2f}")
    dep = [k for k in keys if k not in ("mesh", "outside", "total")]  # the tasks after the mesh
    sa = [sum(t.get(k, 0.0) for k in dep) for t in runs[a]]
    sb = [sum(t.get(k, 0.0) for k in dep) for t in runs[b]]
    print(f"method-dependent tasks ({', '.join(dep)}): {np.median(sa):.2f} and {np.median(sb):.2f};")
    ratio = [x / y for x, y in zip(sa, sb, strict=True)]
    print(f"  ratio per pair {np.round(ratio, 3).tolist()}, median {np.median(ratio):.3f}")
    whole = [x["total"] / y["total"] for x, y in zip(runs[a], runs[b], strict=True)]
    print(f"whole process ratio per pair {np.round(whole, 3).tolist()}, median {np.median(whole):.3f}")


if __name__ == "__main__":
    main()
