"""benchmarks/pairs.py, the whole-process A/B timer BENCHMARKS.md's before/after rows use."""

import sys
import time
from pathlib import Path

import pytest
from bench_modules import load_benchmark

pairs = load_benchmark("pairs")


def _run(cpu, wall, peak=100.0):
    return {
        "user s": cpu * 0.75,
        "sys s": cpu * 0.25,
        "cpu s": cpu,
        "wall s": wall,
        "peak MiB": peak,
        "rc": 0,
    }


def test_summary_takes_medians_and_pairwise_ratios():
    a = [_run(2.0, 4.0), _run(3.0, 9.0), _run(10.0, 5.0)]
    b = [_run(1.0, 2.0), _run(3.0, 3.0), _run(5.0, 10.0)]
    rows = {label: (lo, med, hi) for label, lo, med, hi in pairs.summary(a, b)}
    assert rows["A cpu s"] == (2.0, 3.0, 10.0)
    assert rows["B wall s"] == (2.0, 3.0, 10.0)
    # pair by pair (2, 3, 0.5), not the ratio of the medians (5 / 3)
    assert rows["A/B wall"] == (0.5, 2.0, 3.0)
    assert rows["A/B cpu"] == (1.0, 2.0, 2.0)
    assert "A/B peak" not in rows


def test_summary_without_b_has_no_ratios():
    labels = [r[0] for r in pairs.summary([_run(1.0, 1.0)])]
    assert labels == [f"A {f}" for f in pairs.FIGURES]


def test_a_slower_command_has_the_larger_wall(capsys):
    slow = [sys.executable, "-c", "import time; time.sleep(0.6)"]
    rc = pairs.main(["-n", "2", "--warmup", "0", "--vs", f"{sys.executable} -c pass", "--", *slow])
    out = capsys.readouterr().out
    assert rc == 0
    assert "A: 2 runs counted, exit codes [0]" in out
    ratio = [line for line in out.splitlines() if line.startswith("A/B wall")][0].split()
    assert float(ratio[2]) > 1.0  # min: 0.6 s of sleep against an empty interpreter


def _alive(marker: str) -> bool:
    # a process whose command line carries the marker, anywhere on the machine
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if marker in cmdline.read_bytes().decode(errors="replace"):
                return True
        except OSError:
            pass
    return False


def test_the_time_bound_kills_the_running_group(capsys):
    # the shell waits for its sleep: only killing the whole group ends the run at the bound
    marker = "7.3125"
    t0 = time.monotonic()
    rc = pairs.main(["-n", "3", "--warmup", "0", "--timeout", "0.5", "--", "sh", "-c", f"sleep {marker}; :"])
    out = capsys.readouterr().out
    assert rc == 3 and time.monotonic() - t0 < 4.0
    assert "A: 0 runs counted" in out and "stopped at the time bound" in out
    assert not _alive(f"sleep {marker}")


def test_grandchildren_count_and_a_failing_command_is_flagged(capsys):
    busy = (
        "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass\nraise SystemExit(7)"
    )
    rc = pairs.main(["-n", "1", "--warmup", "0", "--", "sh", "-c", f"{sys.executable} -c '{busy}'; exit $?"])
    out = capsys.readouterr().out
    assert rc == 1 and "exit codes [7]" in out and "exited non-zero" in out
    cpu = [line for line in out.splitlines() if line.startswith("A cpu s")][0].split()
    assert float(cpu[3]) >= 0.28  # the python the shell waited for: 0.3 s of CPU


def test_a_command_that_cannot_start(capsys):
    assert pairs.main(["-n", "1", "--", "/nonexistent/program"]) == 2
    assert "cannot start /nonexistent/program" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["-n", "2"], ["-n", "0", "--", "true"]])
def test_unusable_arguments(argv):
    assert pairs.main(argv) == 2
