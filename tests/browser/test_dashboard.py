"""The dashboard in headless Chromium against a real ``labd serve`` on the simulated plant.

Every check of an effect goes through the API (GET /api/status), not only the page; every
test also fails on a JavaScript error or on any request that leaves localhost (``page``).
"""

from __future__ import annotations

import math
import os
import signal
from pathlib import Path

import pytest
from browser_support import TOKEN, VIEWPORT, Daemon, Requests, wait_until
from playwright.sync_api import BrowserContext, Page, expect
from screenshots import screenshot_dir

from labd.daemon.channel import ask_control, control_socket_path

pytestmark = pytest.mark.timeout(30)

FIGURES = screenshot_dir()

# Pixels of the theta series (#1f5fbf) on the theta chart's canvas.
COUNT_THETA_PIXELS = """(canvas) => {
  const ctx = canvas.getContext("2d");
  const {data} = ctx.getImageData(0, 0, canvas.width, canvas.height);
  let n = 0;
  for (let i = 0; i < data.length; i += 4) {
    if (Math.abs(data[i] - 31) < 40 && Math.abs(data[i + 1] - 95) < 40
        && Math.abs(data[i + 2] - 191) < 40 && data[i + 3] > 128) n++;
  }
  return n;
}"""


def open_dashboard(page: Page, daemon: Daemon, state: str = "IDLE") -> None:
    page.goto(f"{daemon.url}/")
    expect(page.get_by_test_id("state")).to_have_attribute("data-state", state)
    expect(page.get_by_test_id("connection")).to_have_attribute("data-up", "true")


def samples(page: Page, testid: str = "theta-chart") -> int:
    return int(page.get_by_test_id(testid).get_attribute("data-samples") or 0)


def wait_samples(page: Page, at_least: int, testid: str = "theta-chart") -> None:
    page.wait_for_function(
        "([id, n]) => Number(document.querySelector(`[data-testid=\"${id}\"]`)"
        ".dataset.samples) >= n", arg=[testid, at_least])


def wait_state(daemon: Daemon, state: str, timeout_s: float = 5.0) -> None:
    wait_until(lambda: daemon.status()["state"] == state, timeout_s, f"state {state}")


def test_charts_advance_with_telemetry(idle_daemon: Daemon, page: Page) -> None:
    open_dashboard(page, idle_daemon)
    expect(page.get_by_test_id("mode")).to_have_text("SIMULATED")
    n0 = samples(page)
    wait_samples(page, n0 + 20)  # ~2 s of telemetry at every=2
    for chart in ("u-chart", "pressure-chart", "timing-chart"):
        assert samples(page, chart) > 0, chart
    theta_pixels = page.get_by_test_id("theta-chart").evaluate(COUNT_THETA_PIXELS)
    assert theta_pixels > 50, "the theta trace was not drawn on the canvas"
    expect(page.get_by_test_id("theta-readout")).to_contain_text("θ")
    # What the loop got from the OS, as the daemon reports it.
    realtime = idle_daemon.status()["realtime"]
    readout = page.get_by_test_id("realtime-readout")
    if realtime["priority"] is not None:
        expect(readout).to_contain_text(f"SCHED_FIFO {realtime['priority']}")
    else:
        expect(readout).to_contain_text("normal priority")
        expect(readout).to_have_attribute("title", "\n".join(realtime["problems"]))
    expect(readout).to_contain_text(
        "memory locked" if realtime["memory_locked"] else "memory not locked")
    # The sim plant's step runs between ticks; its cost is shown apart from the tick's.
    expect(page.get_by_test_id("timing-readout")).to_contain_text("sim plant's step between ticks")


def test_setpoint_asks_token_once_and_theta_follows(idle_daemon: Daemon, page: Page) -> None:
    daemon = idle_daemon
    target = 0.4
    open_dashboard(page, daemon)
    assert abs(daemon.status()["measurement"]["theta_rad"] - target) > 0.2

    page.get_by_test_id("setpoint-theta").fill(str(target))
    page.get_by_test_id("setpoint-apply").click()
    dialog = page.get_by_test_id("token-dialog")
    expect(dialog).to_be_visible()  # the first write got 401
    page.get_by_test_id("token-input").fill(TOKEN)
    page.get_by_test_id("token-submit").click()
    expect(dialog).to_be_hidden()
    wait_until(lambda: daemon.status()["setpoint"]["theta_rad"] == pytest.approx(target),
               5, "the setpoint to reach the daemon")

    page.get_by_test_id("arm").click()
    expect(page.get_by_test_id("state")).to_have_attribute("data-state", "RUNNING")
    assert not dialog.is_visible(), "the token was asked for twice"
    assert daemon.status()["state"] == "RUNNING"

    wait_until(lambda: abs(daemon.status()["measurement"]["theta_rad"] - target) < 0.03,
               15, "theta to follow the setpoint")
    page.wait_for_function(
        "([sel, target]) => Math.abs(JSON.parse(document.querySelector(sel).dataset.last)"
        ".theta - target) < 0.03", arg=['[data-testid="theta-chart"]', target])

    wait_samples(page, samples(page) + 40)  # let the chart show the settled response
    height = page.evaluate("document.documentElement.scrollHeight")
    page.set_viewport_size({"width": VIEWPORT["width"], "height": height})
    page.screenshot(path=str(FIGURES / "dashboard-setpoint.png"))  # README: scripts/screenshot


def test_estop_button(idle_daemon: Daemon, authed: None, page: Page) -> None:
    daemon = idle_daemon
    open_dashboard(page, daemon)
    daemon.http.put("/api/setpoint", json={"theta_rad": 0.3}).raise_for_status()
    daemon.http.post("/api/arm").raise_for_status()
    expect(page.get_by_test_id("state")).to_have_attribute("data-state", "RUNNING")
    wait_until(lambda: daemon.status()["measurement"]["theta_rad"] > 0.25, 15, "the bend")

    page.get_by_test_id("estop").click()
    wait_state(daemon, "ESTOP", 3.0)
    expect(page.get_by_test_id("state")).to_have_attribute("data-state", "ESTOP")
    expect(page.get_by_test_id("fault")).to_contain_text("E-STOP")
    assert daemon.status()["command"]["pressures_bar"] == [0.0, 0.0, 0.0]

    wait_samples(page, samples(page) + 20)  # the vented arm relaxing, for the figure
    page.screenshot(path=str(FIGURES / "dashboard-estop.png"))

    page.get_by_test_id("estop-reset").click()
    wait_state(daemon, "IDLE")
    expect(page.get_by_test_id("state")).to_have_attribute("data-state", "IDLE")
    expect(page.get_by_test_id("estop-reset")).to_be_hidden()


def control_status(daemon: Daemon) -> dict:
    """The control process's status through its socket, with no HTTP (the API may be frozen)."""
    return dict(ask_control(control_socket_path(daemon.data_dir), "status")["status"])


def test_estop_button_vents_while_the_api_process_is_frozen(idle_daemon: Daemon,
                                                            page: Page) -> None:
    daemon = idle_daemon
    open_dashboard(page, daemon)
    door = daemon.status()["estop_url"]
    expect(page.get_by_test_id("estop")).to_have_attribute("data-door", door)  # learnt
    daemon.http.put("/api/setpoint", json={"theta_rad": 0.3}).raise_for_status()
    daemon.http.post("/api/arm").raise_for_status()
    wait_until(lambda: control_status(daemon)["state"] == "RUNNING", 10, "RUNNING")
    api = daemon.status()["api"]["pid"]
    os.kill(api, signal.SIGSTOP)  # the web side wedged: its port answers nothing
    try:
        page.get_by_test_id("estop").click()
        status = wait_until(lambda: (s := control_status(daemon))["state"] == "ESTOP" and s,
                            5, "ESTOP through the control process's own port")
        assert status["command"]["pressures_bar"] == [0.0, 0.0, 0.0]
        expect(page.get_by_test_id("state")).to_have_attribute("data-state", "ESTOP")
    finally:
        os.kill(api, signal.SIGCONT)


def test_a_fault_shows_its_reason_and_stays_until_dismissed(
        idle_daemon: Daemon, authed: None, page: Page) -> None:
    daemon = idle_daemon
    open_dashboard(page, daemon)
    daemon.http.post("/api/arm").raise_for_status()
    wait_state(daemon, "RUNNING")
    # A tip moment far beyond the model's range: the simulated plant diverges, the rig says so.
    daemon.http.put("/api/sim/disturbance",
                    json={"kind": "tip_moment", "value": 0.1}).raise_for_status()
    wait_state(daemon, "FAULT", 10.0)
    expect(page.get_by_test_id("state")).to_have_attribute("data-state", "FAULT")
    expect(page.get_by_test_id("fault")).to_contain_text("diverged")
    daemon.http.put("/api/sim/disturbance", json={"kind": "none"}).raise_for_status()
    page.get_by_test_id("disarm").click()
    wait_state(daemon, "IDLE")
    # Cleared, but it stays in view (marked so) until the user has read and dismissed it.
    expect(page.get_by_test_id("fault")).to_contain_text("cleared, now IDLE")
    expect(page.get_by_test_id("fault")).to_contain_text("diverged")
    page.get_by_test_id("fault-dismiss").click()
    expect(page.get_by_test_id("fault")).to_be_hidden()


def test_wrong_token_is_asked_again_and_retried(idle_daemon: Daemon, context: BrowserContext,
                                                page: Page) -> None:
    context.add_init_script("sessionStorage.setItem('labd.token', 'stale-token');")
    open_dashboard(page, idle_daemon)
    page.get_by_test_id("arm").click()
    expect(page.get_by_test_id("token-dialog")).to_be_visible()
    page.get_by_test_id("token-input").fill(TOKEN)
    page.get_by_test_id("token-submit").click()
    wait_state(idle_daemon, "RUNNING")  # the refused arm was retried with the new token
    assert page.evaluate("sessionStorage.getItem('labd.token')") == TOKEN
    page.get_by_test_id("disarm").click()
    wait_state(idle_daemon, "IDLE")
    expect(page.get_by_test_id("token-dialog")).to_be_hidden()


def test_estop_button_works_while_token_dialog_is_open(idle_daemon: Daemon, page: Page) -> None:
    open_dashboard(page, idle_daemon)
    page.get_by_test_id("arm").click()
    expect(page.get_by_test_id("token-dialog")).to_be_visible()
    page.get_by_test_id("estop").click()  # fails if the dialog covers the button
    wait_state(idle_daemon, "ESTOP", 3.0)
    page.get_by_test_id("token-cancel").click()
    expect(page.get_by_test_id("message")).to_contain_text("cancelled")
    assert idle_daemon.status()["state"] == "ESTOP"


def test_estop_keyboard_shortcuts(idle_daemon: Daemon, page: Page, requests: Requests) -> None:
    daemon = idle_daemon
    state = page.get_by_test_id("state")
    daemon.http.post("/api/arm").raise_for_status()
    wait_state(daemon, "RUNNING")
    open_dashboard(page, daemon, "RUNNING")
    expect(page.get_by_text("Esc", exact=True).first).to_be_visible()  # documented on the page

    page.keyboard.press("Escape")
    wait_state(daemon, "ESTOP", 3.0)
    expect(state).to_have_attribute("data-state", "ESTOP")
    daemon.http.post("/api/estop/reset").raise_for_status()
    expect(state).to_have_attribute("data-state", "IDLE")

    page.get_by_test_id("arm").focus()  # Space must e-stop, not press the focused button
    before = len(requests.urls)
    page.keyboard.press("Space")
    wait_state(daemon, "ESTOP", 3.0)
    expect(state).to_have_attribute("data-state", "ESTOP")
    with page.expect_response(lambda r: "/api/status" in r.url):
        pass  # a sync point: a click on Arm would have sent its request before this poll
    assert not [u for u in requests.urls[before:] if u.endswith("/api/arm")]
    daemon.http.post("/api/estop/reset").raise_for_status()
    expect(state).to_have_attribute("data-state", "IDLE")

    # Typing a space in a text field is typing, not an e-stop ...
    before = len(requests.urls)
    note = page.get_by_test_id("record-note")
    note.click()
    page.keyboard.type("tip mass 3 g")
    expect(note).to_have_value("tip mass 3 g")
    with page.expect_response(lambda r: "/api/status" in r.url):
        pass  # the next status poll: any e-stop request would have gone out before it
    assert not [u for u in requests.urls[before:] if u.endswith("/api/estop")]
    assert daemon.status()["state"] == "IDLE"
    # ... but Escape is an e-stop everywhere.
    note.press("Escape")
    wait_state(daemon, "ESTOP", 3.0)


def test_controller_recording_and_tip_mass(idle_daemon: Daemon, authed: None,
                                           page: Page) -> None:
    daemon = idle_daemon
    open_dashboard(page, daemon)

    # Controller: gains by the paper's names; the API's stability warnings are shown.
    kind = daemon.status()["controller"]["kind"]
    expect(page.get_by_test_id("controller-kind")).to_have_value(kind)
    page.get_by_test_id("gain-kv").fill("0.002")
    page.get_by_test_id("controller-apply").click()
    wait_until(lambda: daemon.status()["controller"]["gains"]["kv"] == pytest.approx(0.002),
               5, "the new gain to reach the daemon")
    warnings = daemon.status()["controller"].get("warnings", [])
    items = page.get_by_test_id("controller-warnings").locator("li")
    if warnings:
        expect(items).to_have_count(len(warnings))
        expect(items.first).to_contain_text(warnings[0])
    else:
        expect(items).to_have_text(["stability conditions met: no warnings"])

    # A gain the daemon refuses (422) is reported with its field, and changes nothing.
    page.get_by_test_id("gain-kv").fill("-1")
    page.get_by_test_id("controller-apply").click()
    expect(page.get_by_test_id("message")).to_contain_text("kv")
    assert daemon.status()["controller"]["gains"]["kv"] == pytest.approx(0.002)

    # Recording with a note; the finished run is listed with its files.
    page.get_by_test_id("record-note").fill("browser test run")
    page.get_by_test_id("record-start").click()
    rec = wait_until(lambda: daemon.status()["recording"], 5, "a recording")
    assert rec["note"] == "browser test run"
    expect(page.get_by_test_id("record-current")).to_contain_text(rec["id"])
    page.get_by_test_id("record-stop").click()
    wait_until(lambda: daemon.status()["recording"] is None, 5, "the recording to stop")
    run = page.locator(f'[data-testid="runs"] li[data-run-id="{rec["id"]}"]')
    expect(run).to_contain_text("browser test run")
    files = daemon.http.get(f"/api/runs/{rec['id']}").json()["files"]
    assert "samples.csv" in files
    for name in files:  # CSV, JSON and any PNG figures of the run
        expect(run.get_by_role("link", name=name, exact=True)).to_have_attribute(
            "href", f"/api/runs/{rec['id']}/files/{name}")

    # Tip mass on the simulated plant: value = -m g.
    expect(page.get_by_test_id("sim-panel")).to_be_visible()
    page.get_by_test_id("tipmass-grams").fill("5")
    page.get_by_test_id("tipmass-attach").click()
    d = wait_until(lambda: (s := daemon.status()["disturbance"])["kind"] == "tip_force" and s,
                   5, "the tip mass")
    assert math.isclose(d["value"], -0.005 * 9.81, rel_tol=1e-9)
    page.get_by_test_id("tipmass-remove").click()
    wait_until(lambda: daemon.status()["disturbance"]["kind"] == "none", 5, "no tip mass")

    # Links: API docs, and the 3D view when the daemon runs one.
    expect(page.get_by_test_id("link-docs")).to_have_attribute("href", "/docs")
    viz_url = daemon.status()["viz_url"]
    if viz_url:
        expect(page.get_by_test_id("link-viz")).to_have_attribute("href", viz_url)


def test_no_request_leaves_localhost(idle_daemon: Daemon, page: Page,
                                     requests: Requests) -> None:
    open_dashboard(page, idle_daemon)
    page.wait_for_load_state("load")
    wait_samples(page, samples(page) + 5)
    resources = page.evaluate(
        "performance.getEntriesByType('resource').map((e) => e.name)")
    requests.urls.extend(resources)
    assert any("/ws/telemetry" in u for u in requests.urls)
    assert any(u.endswith("/js/app.js") for u in requests.urls)
    assert not requests.outside_localhost(), requests.outside_localhost()

    # The 3D view, embedded on request, is served from loopback too (and all it loads).
    viz_url = idle_daemon.status()["viz_url"]
    link = page.get_by_test_id("link-viz")
    if viz_url is None:
        expect(link).to_have_attribute("aria-disabled", "true")
        return
    expect(link).to_have_attribute("href", viz_url)
    page.get_by_test_id("viz-toggle").click()
    expect(page.get_by_test_id("viz-iframe")).to_have_attribute("src", viz_url)
    iframe = page.get_by_test_id("viz-iframe").element_handle()
    frame = iframe.content_frame()
    assert frame is not None
    frame.wait_for_load_state("load")
    assert frame.url.startswith(viz_url)
    assert any(u.startswith(viz_url) for u in requests.urls)
    assert not requests.outside_localhost(), requests.outside_localhost()


@pytest.mark.timeout(90)  # two daemon starts with the 3D view, on a shared machine
def test_reconnects_after_daemon_restart(tmp_path: Path, page: Page) -> None:
    daemon = Daemon(tmp_path / "data")
    daemon.start()
    try:
        open_dashboard(page, daemon)
        wait_samples(page, samples(page) + 5)
        daemon.stop()
        expect(page.get_by_test_id("connection")).to_have_attribute("data-up", "false")
        # Not the last state known: the daemon's state is unknown while it does not answer.
        expect(page.get_by_test_id("state")).to_have_attribute("data-state", "UNREACHABLE")
        expect(page.get_by_test_id("arm")).to_be_disabled()
        daemon.start()
        expect(page.get_by_test_id("connection")).to_have_attribute("data-up", "true")
        wait_samples(page, samples(page) + 5)
        expect(page.get_by_test_id("state")).to_have_attribute("data-state", "IDLE")
    finally:
        daemon.stop()
        daemon.http.close()
