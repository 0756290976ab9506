"""Screenshots of the report for docs/report.md: the cohort page and one dataset page.

The pages are served from 127.0.0.1 and opened in headless Chromium (the system's
/usr/bin/chromium through Playwright, exactly as ``tests/test_report_browser.py`` opens them, and
with the same checks: no broken image, failed request, console error or foreign host), then
captured full-page at 1200 px and written as palette PNGs:

    ctc-cad demo --out ctc-cad-demo
    python benchmarks/report_screenshots.py ctc-cad-demo/results [--out docs/figures] [--dataset ID]

``--dataset`` picks the dataset page (default: the median by number of CT planes of detected
candidates, among pages that show any). Needs the ``test`` extra (playwright) and Debian's chromium package.
"""

from __future__ import annotations

import argparse
import io
import re
import sys
from pathlib import Path

from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser_helpers import browser, open_checked, serve  # noqa: E402 - the test's browser and checks


def _problems(problems: dict) -> dict:
    keys = ("failed", "http_error", "console", "page_error", "foreign", "broken_images")
    return {k: problems[k] for k in keys if problems[k]}


def _small_png(png: bytes, path: Path, *, colours: int) -> Path:
    # a palette of a few hundred colours keeps text and figures crisp at a fraction of the size
    img = Image.open(io.BytesIO(png)).convert("RGB")
    img.quantize(colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
        path, optimize=True
    )
    return path


def _pick_dataset(results: Path) -> str:
    counts = {}
    for page in (results / "datasets").glob("*.html"):
        counts[page.name] = len(
            re.findall(r'<img src="data:image/png;base64,[^"]+" alt="#\d+ ', page.read_text())
        )
    shown = sorted((n, k) for k, n in counts.items() if n)
    if not shown:
        raise SystemExit(f"no dataset page in {results / 'datasets'} shows CT planes")
    return shown[len(shown) // 2][1]  # a typical page, not the longest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "results", type=Path, help="a results folder with report.html (e.g. ctc-cad-demo/results)"
    )
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    ap.add_argument(
        "--dataset", default=None, help="dataset id of the dataset page (default: median number of CT planes)"
    )
    ap.add_argument("--width", type=int, default=1200)
    ap.add_argument("--colours", type=int, default=128)
    args = ap.parse_args(argv)
    if not (args.results / "report.html").is_file():
        raise SystemExit(f"{args.results} has no report.html")
    page_name = f"{args.dataset}.html" if args.dataset else _pick_dataset(args.results)
    args.out.mkdir(parents=True, exist_ok=True)
    shots = {"report_cohort.png": "report.html", "report_dataset.png": f"datasets/{page_name}"}
    with serve(args.results) as base, browser(width=args.width) as context:
        for name, rel in shots.items():
            page, problems = open_checked(context, base + rel)
            bad = _problems(problems)
            if bad:
                raise SystemExit(f"{rel}: {bad}")
            path = _small_png(page.screenshot(full_page=True), args.out / name, colours=args.colours)
            page.close()
            w, h = Image.open(path).size
            print(f"{path}: {rel}, {w} x {h} px, {path.stat().st_size / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
