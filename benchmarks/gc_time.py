"""Time the cyclic garbage collector takes in one ``ctc-cad run``, per generation.

    python benchmarks/gc_time.py STORE.zarr [--methods M] [--caller]

Runs ``ctc-cad -q run STORE --out TMP --model none [--methods M]`` in this process as the
console script does (``workflows.cli.main(..., own_process=True)``: a run's modules imported
first with the collector paused, then frozen), or with ``--caller`` as a library caller
would (``own_process=False``: the collector untouched), and prints the number of passes of
each generation and their seconds (``gc.callbacks``), every full pass over 10 ms with the
time it started and the objects it walked, and the collector's pass at the interpreter's exit
(printed by the callback after the summary). BENCHMARKS.md, "The garbage collector".
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from collections import defaultdict

T0 = time.perf_counter()
PASSES: dict = defaultdict(lambda: [0, 0.0])
_START: dict = {}


def _callback(phase: str, info: dict) -> None:
    if phase == "start":
        _START["t"] = time.perf_counter()
        return
    dt = time.perf_counter() - _START["t"]
    row = PASSES[info["generation"]]
    row[0] += 1
    row[1] += dt
    if info["generation"] == 2 and dt > 0.01:
        print(
            f"  full pass at {_START['t'] - T0:6.2f} s: {dt:.3f} s, {len(gc.get_objects(2))} objects "
            f"in the oldest generation, {info['collected']} collected",
            file=sys.stderr,
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("--methods", default=None)
    ap.add_argument("--caller", action="store_true", help="as a library caller: no preload, no freeze")
    args = ap.parse_args(argv)
    gc.callbacks.append(_callback)
    from ctc_cad.workflows.cli import main as cli_main

    with tempfile.TemporaryDirectory() as tmp:
        cmd = ["-q", "run", args.store, "--out", f"{tmp}/r", "--model", "none"]
        if args.methods:
            cmd += ["--methods", args.methods]
        t = time.perf_counter()
        rc = cli_main(cmd, own_process=not args.caller)
        wall = time.perf_counter() - t
    total = sum(v[1] for v in PASSES.values())
    print(f"exit {rc}, run {wall:.2f} s, collector {total:.3f} s in the run:")
    for g in sorted(PASSES):
        print(f"  generation {g}: {PASSES[g][0]} passes, {PASSES[g][1]:.3f} s")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
