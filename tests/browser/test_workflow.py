"""The dashboard's workflow: gains filled in per law, feedback and faults that stay in view, the
legend following the law, and finished runs overlaid with their spread. (The state badge
when the daemon is unreachable: test_dashboard's restart test.)"""

from __future__ import annotations

import itertools
import math
import statistics
import time

import numpy
import pytest
from browser_support import Daemon, wait_until
from playwright.sync_api import Page, expect
from test_dashboard import open_dashboard, wait_state

from labd.client import LabdClient


def gain(page: Page, name: str) -> float:
    return float(page.get_by_test_id(f"gain-{name}").input_value())


def test_switching_law_fills_the_papers_gains_then_the_last_used(
        idle_daemon: Daemon, authed: None, page: Page) -> None:
    daemon = idle_daemon
    open_dashboard(page, daemon)
    initial = daemon.status()["controller"]
    page.evaluate("localStorage.clear()")
    kind = page.get_by_test_id("controller-kind")
    kind.select_option("pid")  # never used in this browser: the paper's gains, in SI
    assert (gain(page, "Kp"), gain(page, "Kv"), gain(page, "Ki")) == (2e-4, 5e-5, 1e-2)
    page.get_by_test_id("gain-Kp").fill("0.0003")
    page.get_by_test_id("controller-apply").click()
    wait_until(lambda: daemon.status()["controller"]["gains"].get("Kp") == 0.0003, 5,
               "the PID with Kp = 3e-4")
    expect(page.get_by_test_id("message")).to_contain_text("pid applied")
    kind.select_option(initial["kind"])  # used before (it was active): its last gains
    for name, value in initial["gains"].items():
        assert gain(page, name) == pytest.approx(value)
    kind.select_option("pid")  # not active any more: what was applied last
    assert gain(page, "Kp") == 0.0003
    kind.select_option("energy_shaping")  # the sim has the full state: Apply just works
    page.get_by_test_id("controller-apply").click()
    wait_until(lambda: daemon.status()["controller"]["kind"] == "energy_shaping", 5,
               "the energy-shaping law")
    assert daemon.status()["controller"]["gains"]["km"] == 20


def test_feedback_and_faults_stay_in_view_until_dismissed(
        idle_daemon: Daemon, authed: None, page: Page) -> None:
    daemon = idle_daemon
    open_dashboard(page, daemon)
    page.get_by_test_id("disarm").evaluate("b => { b.disabled = false; b.click(); }")  # a 409
    message = page.get_by_test_id("message")
    expect(message).to_contain_text("Disarm failed")
    page.evaluate("window.scrollTo(0, document.body.scrollHeight)")
    assert page.evaluate("window.scrollY") > 0, "the page must be long enough to scroll"
    box = page.get_by_test_id("message-box").bounding_box()
    assert box is not None and box["y"] >= 0 and box["y"] + box["height"] <= 1000
    page.get_by_test_id("message-dismiss").click()
    expect(message).to_be_hidden()

    daemon.http.post("/api/estop").raise_for_status()
    fault = page.get_by_test_id("fault")
    expect(fault).to_contain_text("E-STOP latched")
    box = page.get_by_test_id("fault-box").bounding_box()
    assert box is not None and 0 <= box["y"] < 1000  # still scrolled down


def test_the_old_laws_terms_leave_the_chart_legend(
        idle_daemon: Daemon, authed: None, page: Page) -> None:
    daemon = idle_daemon
    open_dashboard(page, daemon)
    daemon.http.put("/api/controller", json={"kind": "compact", "gains": {
        "kv": 1e-3, "kp": 1e-5, "km": 20, "alpha": 10, "n": 3}}).raise_for_status()
    daemon.http.post("/api/arm").raise_for_status()
    wait_state(daemon, "RUNNING")
    chart = page.get_by_test_id("u-chart")
    expect(chart).to_have_attribute("data-series", "u,u_es,u_di,u_tilde")
    daemon.http.put("/api/controller", json={"kind": "pid", "gains": {
        "Kp": 2e-4, "Kv": 5e-5, "Ki": 1e-2}}).raise_for_status()
    expect(chart).to_have_attribute("data-series", "u,proportional,derivative,integral")


def test_finished_runs_overlay_on_one_chart_with_their_spread(
        idle_daemon: Daemon, authed: None, page: Page) -> None:
    daemon = idle_daemon
    ids = []
    with LabdClient(daemon.url, token=daemon.token) as lab, lab.armed():
        for _ in range(3):
            lab.set_setpoint(0.0)
            lab.wait_until_settled(tolerance_rad=0.01, hold_s=0.3, timeout_s=20)
            with lab.recording(note="repeat") as run:
                time.sleep(0.3)  # the trial's rest before the step, not synchronisation
                lab.set_setpoint(math.pi / 8)
                time.sleep(2.3)  # the trial's length
            ids.append(run["id"])
    open_dashboard(page, daemon)
    for run_id in ids:
        page.locator(f'[data-testid="runs"] li[data-run-id="{run_id}"] '
                     '[data-testid="compare-pick"]').check()
    page.get_by_test_id("compare-runs").click()
    chart = page.get_by_test_id("compare-chart")
    expect(chart).to_have_attribute("data-runs", "3")
    expect(page.get_by_test_id("compare-readout")).to_contain_text("3 runs")

    # The spread the chart reports is the runs' own: theta 1 s after each step.
    with LabdClient(daemon.url) as lab:
        aligned = []
        for run_id in ids:
            rows = lab.samples(run_id)
            step = next(b["t"] for a, b in itertools.pairwise(rows)
                        if b["theta_d"] != a["theta_d"])
            aligned.append(([r["t"] - step for r in rows], [r["theta"] for r in rows]))
    at_1s = [float(numpy.interp(1.0, times, theta)) for times, theta in aligned]
    shown = float(chart.get_attribute("data-std1s") or "nan")
    assert shown == pytest.approx(statistics.stdev(at_1s), rel=0.02, abs=1e-4)
    assert 0 < float(chart.get_attribute("data-max-std") or "nan") < 0.2
