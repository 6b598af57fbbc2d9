"""Refresh docs/images/console.png, the console's live view in the README and docs/console.md.

The plant and the arbiter on the wall clock, ``flipteam console`` with a headless chromium page
(Debian's, .ci/install-browser); the person holds the take-over key for a few seconds, raises the
acceleration, lets go, and the page is captured a few seconds later, when the charts show the
person's stretch of authority, the release and autonomy's return.

``python -m bench.console_screenshot [--out docs/images/console.png]`` from the repository root.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from bench.common import ROOT
from tests.support.console import ConsoleStack, launch_chromium
from tests.support.stack import wait_until


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "images" / "console.png"))
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        cs = ConsoleStack(tmp)
        browser = launch_chromium(pw)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            page.goto(cs.url)
            wait_until(lambda: "you fly" in (page.text_content("#role") or ""), 60, "the pilot page")
            time.sleep(4)
            page.keyboard.down("Space")
            for _ in range(4):
                time.sleep(0.5)
                page.keyboard.press("ArrowUp")
            time.sleep(3)
            page.keyboard.up("Space")
            time.sleep(4)
            page.screenshot(path=args.out, full_page=True)
        finally:
            browser.close()
            cs.stop()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
