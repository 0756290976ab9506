"""Whole-process timings of two commands run in turn, and their ratio pair by pair.

    python benchmarks/pairs.py -n 10 --timeout 2400 --vs 'sh run.sh kernel' -- sh run.sh adaptive-psf

Command A (after ``--``) and command B (``--vs``, one string split as a shell splits words)
run in turn, A B A B ..., ``-n`` times each after ``--warmup`` uncounted runs of each (the
page cache and numba's on-disk cache filled). Each run is timed from outside: wall seconds
by a monotonic clock around the child's start and reaping; user and system seconds and the
peak resident set from the operating system's accounting of the finished child (``wait4``:
the child and every descendant it waited for; the peak is the largest single process, not a
sum; it cannot read below this script's own resident set, which the forked child starts
with: the floor is printed). Every figure is printed as min, median and max; quote the median. The ratios A/B are
taken pair by pair, so that a machine whose speed drifts during the call still gives a
meaningful ratio (BENCHMARKS.md: this machine drifts by 20 % within a session).

Without ``--vs`` only A is timed. The commands get an empty standard input and their output
is discarded. ``--timeout`` bounds the whole call: at the bound, or at Ctrl-C or SIGTERM, the
running command's process group is killed and the finished runs are printed. Exit status 0
when every run was reaped with exit code 0; 1 when a counted run exited non-zero (its times
are printed, but they do not measure the command's work); 2 for unusable arguments or a
command that cannot be started; 3 when the bound or a signal ended the call early.
"""

from __future__ import annotations

import argparse
import os
import resource
import shlex
import signal
import subprocess
import sys
import time

import numpy as np

FIGURES = ("user s", "sys s", "cpu s", "wall s", "peak MiB")


class CannotStart(Exception):
    """A command that cannot be started (no such program, not executable)."""


def _stop(signum, frame):
    raise KeyboardInterrupt  # SIGTERM as Ctrl-C: the running group is killed below


def run_once(cmd: list[str], deadline: float) -> dict | None:
    """One run of ``cmd`` in its own process group; None when ``deadline`` (monotonic) passed
    first. At the deadline or an interrupt (KeyboardInterrupt, re-raised) the group is killed."""
    t0 = time.monotonic()
    try:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    except OSError as exc:
        raise CannotStart(f"cannot start {shlex.join(cmd)}: {exc.strerror or exc}") from None
    try:
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                _kill(proc)
                return None
            time.sleep(0.002)
    except KeyboardInterrupt:  # (SIGTERM too: _stop raises it)
        _kill(proc)
        raise
    wall = time.monotonic() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    try:  # whatever the command left running in its group is not timed: stop it
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    return {
        "user s": usage.ru_utime,
        "sys s": usage.ru_stime,
        "cpu s": usage.ru_utime + usage.ru_stime,
        "wall s": wall,
        "peak MiB": usage.ru_maxrss / 1024.0,  # kB on Linux
        "rc": proc.returncode,
    }


def _kill(proc) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    _, status, _ = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)


def summary(runs_a: list[dict], runs_b: list[dict] | None = None) -> list[tuple[str, float, float, float]]:
    """(label, min, median, max) rows: every figure of A, of B, and the pair ratios A/B of
    user, cpu and wall (pairs cut to the shorter list)."""
    rows = []
    for name, runs in (("A", runs_a), ("B", runs_b or [])):
        for f in FIGURES:
            v = np.array([r[f] for r in runs], float)
            if len(v):
                rows.append((f"{name} {f}", float(v.min()), float(np.median(v)), float(v.max())))
    if runs_b:
        n = min(len(runs_a), len(runs_b))
        for f in ("user s", "cpu s", "wall s"):
            r = np.array([runs_a[i][f] / runs_b[i][f] for i in range(n) if runs_b[i][f] > 0], float)
            if len(r):
                rows.append((f"A/B {f.split()[0]}", float(r.min()), float(np.median(r)), float(r.max())))
    return rows


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        print("pairs.py: give command A after --", file=sys.stderr)
        return 2
    cut = argv.index("--")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=5, help="counted runs of each command (default 5)")
    ap.add_argument("--warmup", type=int, default=1, help="uncounted runs of each first (default 1)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="bound on the whole call, s (default 3600)")
    ap.add_argument("--vs", default=None, help="command B, one string split as a shell splits words")
    args = ap.parse_args(argv[:cut])
    cmd_a, cmd_b = argv[cut + 1 :], shlex.split(args.vs) if args.vs else None
    if not cmd_a or args.n < 1 or args.warmup < 0:
        print("pairs.py: need command A, -n >= 1 and --warmup >= 0", file=sys.stderr)
        return 2
    deadline = time.monotonic() + args.timeout
    cmds = [("A", cmd_a)] + ([("B", cmd_b)] if cmd_b else [])
    runs: dict[str, list[dict]] = {"A": [], "B": []}
    early = False
    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        for k in range(args.warmup + args.n):
            for name, cmd in cmds:
                r = run_once(cmd, deadline)
                if r is None:
                    early = True
                    break
                if k >= args.warmup:
                    runs[name].append(r)
            if early:
                break
    except CannotStart as exc:
        print(f"pairs.py: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        early = True
    finally:
        signal.signal(signal.SIGTERM, previous)
    print("A = " + shlex.join(cmd_a))
    if cmd_b:
        print("B = " + shlex.join(cmd_b))
    for name, _ in cmds:
        rcs = [r["rc"] for r in runs[name]]
        print(f"{name}: {len(rcs)} runs counted, exit codes {sorted(set(rcs))}")
    floor = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"peak MiB cannot read below this script's own {floor:.1f} MiB")
    print(f"{'':16s}{'min':>12s}{'median':>12s}{'max':>12s}")
    for label, lo, med, hi in summary(runs["A"], runs["B"] if cmd_b else None):
        digits = 4 if label.startswith("A/B") else 3
        print(f"{label:16s}{lo:12.{digits}f}{med:12.{digits}f}{hi:12.{digits}f}")
    failed = any(r["rc"] != 0 for name, _ in cmds for r in runs[name])
    if failed:
        print("a command exited non-zero: its times do not measure its work")
    if early:
        print("stopped at the time bound or by a signal: the runs above are those that finished")
        return 3
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
