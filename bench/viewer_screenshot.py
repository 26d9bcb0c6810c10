"""A screenshot of the live web viewer from a running stack (docs/img/viewer.png).

    python bench/viewer_screenshot.py [-o docs/img/viewer.png] [--warmup 4] [--size 1360x800]

Starts the end-to-end tests' replay stack (tests/stack.py: router, replay
gateways looping a synthetic dance, tracker, all on loopback), ``fusepose
view`` on a free port and Debian's Chromium (headless, driven by Playwright),
waits ``--warmup`` seconds of poses and saves the whole page.  Prints what the
page reports (poses drawn, state, lookup, rate, latency).  Needs /usr/bin/chromium.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import Error as PlaywrightError
from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from stack import HANG_BOUND_S, ReplayStack  # noqa: E402  (tests/ is not a package)

from common.net.transport import free_port  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def _size(text: str) -> dict:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    return {"width": width, "height": height}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", default=str(ROOT / "docs" / "img" / "viewer.png"))
    parser.add_argument("--warmup", type=float, default=4.0, help="seconds of poses first")
    parser.add_argument("--size", type=_size, default=_size("1360x800"), help="viewport")
    args = parser.parse_args()
    if not Path(CHROMIUM).exists():
        print(f"viewer_screenshot: {CHROMIUM} is missing (apt-get install chromium)",
              file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        stack = ReplayStack(Path(tmp)).start()
        try:
            port = free_port()
            stack.procs.start("viewer", "view", "--port", str(port))
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport=args.size)
                _open(page, f"http://127.0.0.1:{port}/")
                page.wait_for_function("window.fuseposeViewer.posesDrawn > 0 && "
                                       "window.fuseposeViewer.depthFrames > 0",
                                       timeout=HANG_BOUND_S * 1e3)
                time.sleep(args.warmup)
                Path(args.output).parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=args.output)
                state = page.evaluate("(({posesDrawn, depthFrames, tracker, state, lookup, "
                                      "rateHz, latencyP50Ms, visibility}) => ({posesDrawn, "
                                      "depthFrames, tracker, state, lookup, rateHz, "
                                      "latencyP50Ms, visibility}))(window.fuseposeViewer)")
                browser.close()
        finally:
            stack.stop()
    print(f"saved {args.output}")
    for name, value in state.items():
        print(f"  {name:14s} {value}")
    return 0


def _open(page, url: str) -> None:
    """The page, once the viewer answers (it starts in parallel with the browser)."""
    deadline = time.monotonic() + HANG_BOUND_S
    while True:
        try:
            page.goto(url)
            return
        except PlaywrightError:   # connection refused while the viewer starts
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


if __name__ == "__main__":
    sys.exit(main())
