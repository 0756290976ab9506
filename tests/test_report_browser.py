"""The report in a real browser (issue 12): the cohort page and a dataset page of a demo-like run,
served from 127.0.0.1 and opened in headless Chromium, show every image and fetch nothing that
fails and nothing from another host."""

from __future__ import annotations

import re

import pytest
from browser_helpers import CHROMIUM, browser, open_checked, serve

from ctc_cad.workflows.cohort import run_cohort
from ctc_cad.workflows.synth import synth_cohort

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not CHROMIUM.exists(),
        reason=f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium; .ci/run installs it)",
    ),
]


@pytest.fixture(scope="module")
def demo_like(tmp_path_factory):
    """What `ctc-cad demo` makes, at the smallest size that still has polyps and false positives."""
    root = tmp_path_factory.mktemp("browser")
    synth_cohort(root / "data", patients=2, seed=2005, scale="test")
    out = root / "results"
    summary = run_cohort(
        [root / "data"], out, methods="kernel,two-stage", scheduler="synchronous", progress=False
    )
    assert summary["n_failed"] == 0 and (out / "report.html").is_file()
    return out, summary


def _clean(problems):
    for key in ("failed", "http_error", "console", "page_error", "foreign", "broken_images"):
        assert problems[key] == [], (key, problems[key])


def test_cohort_and_dataset_page_in_headless_chromium(demo_like):
    out, summary = demo_like
    with serve(out) as base, browser() as context:
        page, problems = open_checked(context, base + "report.html")
        _clean(problems)
        alts = [alt for alt, _ in problems["images"]]
        assert any(a.startswith("False positives per dataset against the threshold N") for a in alts), alts
        assert any(a.startswith("FROC: per-polyp sensitivity") for a in alts), alts
        assert (
            page.locator("h2", has_text="Sensitivity by size class with 95 % confidence intervals").count()
            == 1
        )
        # the dataset pages, as linked from the cohort page; one with CT planes of its detections
        links = page.eval_on_selector_all(
            "a[href^='datasets/']", "els => els.map(e => e.getAttribute('href'))"
        )
        assert len(links) == len(summary["datasets"])
        page.close()
        shown = 0
        for href in links:
            sub, problems = open_checked(context, base + href)
            _clean(problems)
            assert sub.locator("nav a").get_attribute("href") == "../report.html"
            ct = [a for a, _ in problems["images"] if re.match(r"#\d+ ", a)]
            sub.close()
            if ct:
                shown += 1
                break  # one dataset page with its gallery is the check; the others load the same way
        assert shown == 1, "no dataset page with CT planes of a detected candidate"


def test_the_browser_check_sees_what_it_must(tmp_path):
    """The same check on a page that is broken in every way it looks for."""
    (tmp_path / "bad.html").write_text(
        '<!DOCTYPE html><html><head><link rel="icon" href="data:,"></head><body>'
        '<img src="missing.png" alt="gone"><img src="http://example.invalid/x.png" alt="remote">'
        "<script>console.error('boom')</script></body></html>"
    )
    with serve(tmp_path) as base, browser() as context:
        page, problems = open_checked(context, base + "bad.html")
        page.close()
    assert sorted(problems["broken_images"]) == ["gone", "remote"]
    assert problems["http_error"] == [(base + "missing.png", 404)]
    assert problems["foreign"] == ["http://example.invalid/x.png"]
    assert "boom" in problems["console"]
