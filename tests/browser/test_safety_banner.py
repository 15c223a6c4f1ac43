"""The dashboard shows saturation and unreachable setpoints while they last."""

from __future__ import annotations

import pytest
from browser_support import Daemon, wait_until
from playwright.sync_api import Page, expect

pytestmark = pytest.mark.timeout(30)


def test_saturation_and_setpoint_warnings_show_while_they_last(idle_daemon: Daemon,
                                                                 page: Page) -> None:
    page.goto(f"{idle_daemon.url}/")
    banner = page.get_by_test_id("safety")
    expect(banner).to_be_hidden()
    idle_daemon.http.put("/api/setpoint", json={"theta_rad": 2.4}).raise_for_status()
    expect(banner).to_contain_text("the input will saturate")
    idle_daemon.http.post("/api/arm").raise_for_status()
    wait_until(lambda: idle_daemon.status()["saturation"] is not None, 10, "saturation")
    expect(banner.locator('li[data-kind="saturation"]')).to_contain_text("Input saturated")
    idle_daemon.http.post("/api/disarm").raise_for_status()
    expect(banner.locator('li[data-kind="saturation"]')).to_have_count(0)
    idle_daemon.http.put("/api/setpoint", json={"theta_rad": 1.0}).raise_for_status()
    expect(banner).to_be_hidden()
