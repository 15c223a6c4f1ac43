"""Render the 3D view in headless chromium to a PNG: ``python tests/viz/screenshot.py OUT.png``.

Used by test_screenshot.py: software WebGL (SwiftShader) draws a frame in about half a second,
so a screenshot takes 20-30 s. It serves a simulated snapshot (the paper's n = 3 chain under
a -10 N tip force, the ghost at theta_d = pi/2), loads the page in Debian's chromium, closes
the "software rendering" notice, waits for 30 animation frames and saves the page.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from playwright.sync_api import sync_playwright

from labd.model import Chain
from labd.runs import Snapshot, State
from labd.viz import VizServer

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]  # fmt: skip
FRAMES = "() => new Promise(r => { let n = 0; const f = () => ++n > 30 ? r() : requestAnimationFrame(f); f(); })"  # noqa: E501


def main(out: Path) -> None:
    chain = Chain.paper(3, length=0.1, mass=1.5, stiffness=5.0, damping=0.01)
    snapshot = Snapshot(
        t=3.2, tick=128, state=State.RUNNING, theta=1.1, theta_d=math.pi / 2, theta_dot=0.0,
        phi=0.6, phi_d=0.6, u=1.0, estimate=-10.0, estimate_kind="d0",
        controller="energy_shaping", q=(0.5, 0.4, 0.2), disturbance="tip_force",
    )  # fmt: skip
    with VizServer(chain) as viz, sync_playwright() as p:
        viz.publish(snapshot)
        assert viz.flush()
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1024, "height": 640})
            page.goto(viz.url)
            page.locator("button.mantine-Notification-closeButton").click(timeout=30_000)
            page.evaluate(FRAMES)
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out))
        finally:
            browser.close()


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("docs/figures/viz.png"))
