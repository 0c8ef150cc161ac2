"""Takes the README's two screenshots (docs/img/participant.png, docs/img/console.png) from a
real `hitl-app serve` in Debian's headless Chromium: the participant's page a few seconds into
a session (960 x 600), and the console beside it (1280 x 800). Run it by hand after a change
to either page: `python docs/take_screenshots.py`."""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

from hitl_app.bench.gui import CHROMIUM, CHROMIUM_ARGS

IMG = Path(__file__).with_name("img")


def main() -> None:
    sessions = Path(tempfile.mkdtemp(prefix="hitl-shots-"))
    argv = [sys.executable, "-m", "hitl_app", "serve", "--port", "0", "--console-port", "0",
            "--page-port", "0", "--duration", "60", "--sessions", str(sessions)]  # fmt: skip
    serve = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = serve.stdout.readline()
        second = serve.stdout.readline()
        participant = re.search(r"participant\s+(http://\S+)", first).group(1)
        console = re.search(r"console\s+(http://\S+)", second).group(1)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 960, "height": 600})
            page.goto(participant, timeout=30_000)
            page.locator("#s-button").click(timeout=30_000)
            time.sleep(8)  # the countdown, then a few seconds of driving
            page.screenshot(path=str(IMG / "participant.png"))
            desk = browser.new_page(viewport={"width": 1280, "height": 800})
            desk.goto(console, timeout=30_000)
            time.sleep(6)  # the live plots fill
            desk.screenshot(path=str(IMG / "console.png"))
            browser.close()
    finally:
        serve.terminate()
        serve.communicate(timeout=30)


if __name__ == "__main__":
    main()
