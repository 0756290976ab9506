"""benchmarks/stage_timeline.py's split of a run's wall time into segments."""

import pytest
from bench_modules import load_benchmark

tl = load_benchmark("stage_timeline")


def test_segments_add_up_to_the_wall_time():
    recs = [
        ("mesh", 1.0, 3.0),
        ("warm", 1.5, 2.0),
        ("mesh", 1.2, 6.0),
        ("split", 6.0, 6.5),
        ("curvature", 6.5, 7.5),
        ("curvature", 6.5, 8.0),
        ("psf", 7.5, 8.2),
        ("merge", 8.2, 8.3),
        ("candidates", 8.3, 10.0),
        ("match", 10.0, 10.1),
        ("finish", 10.1, 12.0),
    ]
    seg = tl.segments({"end": 15.0, "recs": recs})
    assert seg["start"] == 1.0 and seg["mesh"] == 5.0
    assert seg["post-mesh"] == pytest.approx(2.3) and seg["candidates"] == pytest.approx(1.7)
    assert seg["gaps"] == pytest.approx(0.1)  # the match task
    assert seg["tail"] == 3.0
    parts = ("start", "mesh", "post-mesh", "candidates", "finish", "gaps", "tail")
    assert sum(seg[k] for k in parts) == pytest.approx(seg["wall"])
    assert seg["thread s: curvature"] == pytest.approx(2.5) and seg["thread s: cells"] == 0


def test_cpu_segments_add_up_to_the_process_cpu():
    # (kind, wall start, wall end, cpu at start, cpu at end): two threads, CPU grows faster
    recs = [
        ("mesh", 1.0, 4.0, 1.5, 6.0),
        ("mesh", 1.0, 5.0, 1.5, 8.0),
        ("curvature", 5.0, 6.0, 8.0, 9.5),
        ("merge", 6.0, 6.1, 9.5, 9.6),
        ("candidates", 6.1, 8.0, 9.6, 11.5),
        ("finish", 8.0, 9.0, 11.5, 12.4),
    ]
    seg = tl.segments({"end": 10.0, "cpu": 13.0, "recs": recs})
    assert seg["cpu s: start"] == 1.5 and seg["cpu s: mesh"] == 6.5
    assert seg["cpu s: post-mesh"] == pytest.approx(1.6) and seg["cpu s: candidates"] == pytest.approx(1.9)
    assert seg["cpu s: finish"] == pytest.approx(0.9) and seg["cpu s: tail"] == pytest.approx(0.6)
    parts = ("start", "mesh", "post-mesh", "candidates", "finish", "tail")
    assert sum(seg[f"cpu s: {k}"] for k in parts) == pytest.approx(seg["cpu s: all"])
