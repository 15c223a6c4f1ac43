"""The README's dashboard screenshot, reproducibly: ``scripts/screenshot [OUT.png]``.

Starts ``labd serve`` on the sim profile (its own data folder, a free port, the 3D view on as
``scripts/serve`` runs it), records three trials of a step to pi/8 (the repeatability
experiment, for the comparison chart), arms at rest and opens the dashboard in Debian's
headless chromium (driven by Playwright, which downloads nothing): it ticks the three runs
and opens their comparison; two seconds later it types a setpoint of 0.4 rad and applies
it, and eight seconds into the response the whole page is saved, RUNNING (default
docs/figures/dashboard.png).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

from labd.client import LabdClient

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]
TOKEN = "screenshot"
WIDTH = 1440
SETPOINT_RAD = 0.4


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def trials(lab: LabdClient, count: int) -> list[str]:
    """The repeatability experiment: ``count`` recorded steps from rest to pi/8."""
    ids = []
    with lab.armed():
        for number in range(count):
            lab.set_setpoint(0.0)
            lab.wait_until_settled(tolerance_rad=0.01, hold_s=0.3, timeout_s=20)
            with lab.recording(note=f"repeatability, trial {number + 1}") as run:
                time.sleep(0.3)  # the trial's rest before the step, not synchronisation
                lab.set_setpoint(math.pi / 8)
                time.sleep(2.3)  # the trial's length
            ids.append(run["id"])
    return ids


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", type=Path, default=ROOT / "docs/figures/dashboard.png")
    args = parser.parse_args()
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="labd-screenshot-") as data:
        env = dict(os.environ, LABD_TOKEN=TOKEN, LABD_DATA_DIR=data)
        labd = Path(sys.executable).with_name("labd")
        serve = subprocess.Popen([str(labd), "serve", "--profile", "sim", "--port", str(port)],
                                 env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with LabdClient(url, token=TOKEN, name="screenshot") as lab:
                deadline = time.monotonic() + 120
                while True:  # until the daemon answers (start-up compiles nothing: set up)
                    try:
                        lab.status()
                        break
                    except Exception:
                        if serve.poll() is not None or time.monotonic() > deadline:
                            raise
                        time.sleep(0.2)
                ids = trials(lab, 3)
                lab.set_setpoint(0.0)
                lab.arm()
                lab.wait_until_settled(tolerance_rad=0.01, hold_s=0.5, timeout_s=30)
                shoot(url, ids, args.out)
                print(f"{args.out}: {lab.status()['state']} at theta_d = {SETPOINT_RAD} rad, "
                      f"runs {', '.join(ids)} compared")
                lab.disarm()
        finally:
            serve.terminate()
            serve.wait(timeout=30)
    return 0


def shoot(url: str, ids: list[str], out: Path) -> None:
    """The page at rest for two seconds, a setpoint typed in, eight seconds of response."""
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        context = browser.new_context(viewport={"width": WIDTH, "height": 1000})
        context.add_init_script(f"sessionStorage.setItem('labd.token', {TOKEN!r});")
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(f"{url}/")
        page.wait_for_selector('[data-testid="state"][data-state="RUNNING"]')
        page.wait_for_selector('[data-testid="connection"][data-up="true"]')
        for run_id in ids:
            page.locator(f'[data-testid="runs"] li[data-run-id="{run_id}"] '
                         '[data-testid="compare-pick"]').check()
        page.get_by_test_id("compare-runs").click()
        page.wait_for_selector(f'[data-testid="compare-chart"][data-runs="{len(ids)}"]')
        # The strip charts start at the page's load (40 samples a second).
        chart = '[data-testid="theta-chart"]'
        enough = "([sel, n]) => Number(document.querySelector(sel).dataset.samples) >= n"
        page.wait_for_function(enough, arg=[chart, 80], timeout=60_000)
        page.get_by_test_id("setpoint-theta").fill(str(SETPOINT_RAD))
        page.get_by_test_id("setpoint-apply").click()
        start = int(page.get_attribute(chart, "data-samples") or 0)
        page.wait_for_function(enough, arg=[chart, start + 320], timeout=60_000)
        height = page.evaluate("document.documentElement.scrollHeight")
        page.set_viewport_size({"width": WIDTH, "height": height})
        out.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(out))
        browser.close()
        if errors:
            raise RuntimeError(f"JavaScript errors on the page: {errors}")


if __name__ == "__main__":
    sys.exit(main())
