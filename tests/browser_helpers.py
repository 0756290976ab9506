"""Headless Chromium (Debian's /usr/bin/chromium) through Playwright, for the report's browser test.

Never ``playwright install``: the browser is the system's, launched with networking extras off.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import tempfile
import threading
from pathlib import Path
from urllib.parse import urlsplit

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        pass


@contextlib.contextmanager
def serve(folder: Path):
    """A local http.server on 127.0.0.1 (a free port) serving ``folder``; yields its base URL."""
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


@contextlib.contextmanager
def browser(*, width: int = 1200):
    """A Playwright browser context of the system Chromium with a fresh profile."""
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="ctc-cad-chromium-") as profile, sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            profile,
            executable_path=str(CHROMIUM),
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": width, "height": 900},
        )
        try:
            yield context
        finally:
            context.close()


def open_checked(context, url: str) -> tuple[object, dict]:
    """Open ``url`` and record what went wrong: failed requests, HTTP errors, console errors,
    page errors, requests to any host but 127.0.0.1, and images that did not decode.

    Returns
    -------
    page, problems : the Playwright page (still open) and a dict of lists (empty when clean),
        plus ``images``: [(alt, naturalWidth)] of every <img>.
    """
    problems: dict[str, list] = {
        "failed": [],
        "http_error": [],
        "console": [],
        "page_error": [],
        "foreign": [],
    }
    page = context.new_page()

    def on_request(req):
        parts = urlsplit(req.url)
        if parts.scheme not in ("data", "about") and parts.hostname != "127.0.0.1":
            problems["foreign"].append(req.url)

    page.on("request", on_request)
    page.on("requestfailed", lambda req: problems["failed"].append((req.url[:120], req.failure)))
    page.on(
        "response", lambda r: problems["http_error"].append((r.url, r.status)) if r.status >= 400 else None
    )
    page.on("console", lambda m: problems["console"].append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems["page_error"].append(str(e)))
    page.goto(url, wait_until="load")
    page.wait_for_load_state("networkidle")
    images = page.evaluate("Array.from(document.images).map(i => [i.alt, i.complete ? i.naturalWidth : 0])")
    problems["broken_images"] = [alt for alt, w in images if not w > 0]
    return page, {**problems, "images": images}
