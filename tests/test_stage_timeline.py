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
