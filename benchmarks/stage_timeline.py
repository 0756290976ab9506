"""Where the wall time of whole ``ctc-cad run`` processes goes, stage by stage, for two methods in turn.

    python benchmarks/stage_timeline.py STORE.zarr [--methods kernel adaptive-psf] [--pairs 6]

Each run is a fresh ``ctc-cad -q run STORE --methods M --model none`` child process with the
default scheduler (two threads on this machine), the two methods in turn after one warm-up
pair. Inside the child a dask callback records every task's start and end on one monotonic
clock (from just before the CLI is imported), so the run's wall time splits into segments
that add up to it:

- ``start``: imports, store checks and graph building, until the first mesh task starts
  (its CPU row also counts the interpreter's own start-up, which the wall clock, started by
  the child's first line, does not);
- ``mesh``: the mesh stage (statistics, lumen, slabs, merge; the warm-up task runs beside it);
- ``post-mesh``: from the mesh's end to the last ``merge`` task's end (the split, the chunks,
  and for ``adaptive-psf`` the cells and sigma tasks beside them);
- ``candidates``, ``finish`` (the dataset's results folder), and the small gaps between tasks;
- ``tail``: after the last task (summary.json, the cohort figures and report.html).

The medians over the pairs are printed per segment, with the median of the pairs'
differences (medians do not add: the segments' differences need not sum to the whole
run's); the process's CPU
seconds (every thread's, read at the task events that bound each segment) per segment; and
the thread time of the method-dependent task kinds (the sum of their durations on both
threads). The
pairs' wall times spread by 10-20 % on this machine: compare the segments, not one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

CHILD = r"""
import json, resource, sys, time
T0 = time.perf_counter()
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)  # every thread of the process
    return r.ru_utime + r.ru_stime
from dask.callbacks import Callback
recs, start = [], {}
class Timer(Callback):
    def _pretask(self, key, dsk, state):
        start[key] = (time.perf_counter() - T0, cpu())
    def _posttask(self, key, result, dsk, state, id):
        name = str(key[0] if isinstance(key, tuple) else key)
        t, c = start.pop(key)
        recs.append((name.split("-")[0], t, time.perf_counter() - T0, c, cpu()))
from ctc_cad.workflows.cli import main
with Timer():
    try:
        rc = main(sys.argv[2:], own_process=True)  # as the ctc-cad command runs (its imports first)
    except SystemExit as exc:
        rc = exc.code
if rc:
    sys.exit(rc)  # a failed run is not timed
json.dump({"end": time.perf_counter() - T0, "cpu": cpu(), "recs": recs}, open(sys.argv[1], "w"))
"""

KINDS = ("warm", "split", "cells", "psf", "curvature", "merge", "candidates", "finish")


def segments(run: dict) -> dict:
    """The wall-time segments (s) of one recorded run (module docstring) and the thread time of
    each task kind in ``KINDS``."""
    recs = run["recs"]

    def span(kind):
        rows = [r for r in recs if r[0] == kind]
        return (min(r[1] for r in rows), max(r[2] for r in rows)) if rows else (np.nan, np.nan)

    def cpu_at(t):
        # the process's CPU when the task event nearest before wall time t was recorded
        events = [(r[1], r[3]) for r in recs] + [(r[2], r[4]) for r in recs]
        before = [c for w, c in events if w <= t + 1e-9]
        return max(before) if before else 0.0

    m0, m1 = span("mesh")
    c0, c1 = span("candidates")
    f0, f1 = span("finish")
    last = max(r[2] for r in recs)
    seg = {
        "start": m0,
        "mesh": m1 - m0,
        "post-mesh": span("merge")[1] - m1,
        "candidates": c1 - c0,
        "finish": f1 - f0,
    }
    seg["gaps"] = (last - m0) - sum(v for k, v in seg.items() if k != "start")
    seg["tail"] = run["end"] - last
    seg["wall"] = run["end"]
    if "cpu" in run:  # CPU s of every thread of the process in each segment
        marks = [m0, m1, m1 + seg["post-mesh"], c1, last]
        cpus = [cpu_at(t) for t in marks]
        seg["cpu s: start"] = cpus[0]
        seg["cpu s: mesh"] = cpus[1] - cpus[0]
        seg["cpu s: post-mesh"] = cpus[2] - cpus[1]
        seg["cpu s: candidates"] = cpus[3] - cpus[2]
        seg["cpu s: finish"] = cpus[4] - cpus[3]
        seg["cpu s: tail"] = run["cpu"] - cpus[4]
        seg["cpu s: all"] = run["cpu"]
    for k in KINDS:
        seg[f"thread s: {k}"] = sum(r[2] - r[1] for r in recs if r[0] == k)
    return seg


def run_once(store: str, method: str, tmp: str) -> dict:
    out, rec = os.path.join(tmp, "out"), os.path.join(tmp, "timeline.json")
    subprocess.run(["rm", "-rf", out], check=True)
    cmd = [
        sys.executable,
        "-c",
        CHILD,
        rec,
        "-q",
        "run",
        store,
        "--out",
        out,
        "--methods",
        method,
        "--model",
        "none",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"{method} run failed:\n{done.stderr[-2000:]}")
    with open(rec) as f:
        return json.load(f)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--methods", nargs=2, default=["kernel", "adaptive-psf"])
    ap.add_argument("--pairs", type=int, default=6)
    args = ap.parse_args(argv)
    if args.pairs < 1:
        ap.error("--pairs must be at least 1")
    rows: dict[str, list[dict]] = {m: [] for m in args.methods}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.pairs + 1):  # the first pair warms the caches, not counted
            for m in args.methods:
                seg = segments(run_once(args.store, m, tmp))
                if k:
                    rows[m].append(seg)
    a, b = args.methods
    print(f"| medians of {args.pairs} pairs, s | {a} | {b} | {b} - {a}, pair by pair |")
    print("|---|---|---|---|")
    for key in rows[a][0]:
        ma = float(np.median([r[key] for r in rows[a]]))
        mb = float(np.median([r[key] for r in rows[b]]))
        diff = float(np.median([rb[key] - ra[key] for ra, rb in zip(rows[a], rows[b], strict=True)]))
        print(f"| {key} | {ma:.3f} | {mb:.3f} | {diff:+.3f} |")
    ratio = np.median([rb["wall"] / ra["wall"] for ra, rb in zip(rows[a], rows[b], strict=True)])
    print(f"\nwall {b}/{a}, median of the pairs' ratios: {ratio:.3f}")


if __name__ == "__main__":
    main()
