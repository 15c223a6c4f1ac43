"""Helpers of the browser tests: a ``labd serve`` subprocess, polling with a deadline."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
from served import Served

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
]
TOKEN = "browser-test-token"
LABD = Path(sys.executable).with_name("labd")
LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]"}
VIEWPORT = {"width": 1440, "height": 1000}


def wait_until(predicate: Callable[[], Any], timeout_s: float, what: str,
               interval_s: float = 0.05) -> Any:
    """Poll ``predicate`` until it returns something truthy; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval_s)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what} (last: {last!r})")


class Daemon(Served):
    """``labd serve`` on the sim profile with the 3D view, for a browser to drive."""

    def __init__(self, data_dir: Path) -> None:
        super().__init__(data_dir, viz=True, token=TOKEN)
        self.initial_controller: dict[str, Any] | None = None

    def start(self, timeout_s: float = 30.0) -> Daemon:
        super().start(timeout_s)
        if self.initial_controller is None:
            self.initial_controller = self.status()["controller"]
        return self

    def to_idle(self) -> None:
        """Whatever the state, back to IDLE with a zero setpoint and no disturbance."""
        state = self.status()["state"]
        if state == "ESTOP":
            self.http.post("/api/estop/reset").raise_for_status()
        elif state in {"ARMED", "RUNNING", "FAULT"}:
            self.http.post("/api/disarm").raise_for_status()
        if self.status()["recording"] is not None:
            self.http.post("/api/runs/current/stop").raise_for_status()
        self.http.put("/api/setpoint", json={"theta_rad": 0.0}).raise_for_status()
        self.http.put("/api/sim/disturbance", json={"kind": "none"}).raise_for_status()
        if self.initial_controller:
            current = self.status()["controller"]
            if (current["kind"], current["gains"]) != (self.initial_controller["kind"],
                                                       self.initial_controller["gains"]):
                self.http.put("/api/controller", json={
                    "kind": self.initial_controller["kind"],
                    "gains": self.initial_controller["gains"]}).raise_for_status()
        assert self.status()["state"] == "IDLE"


@dataclass
class Requests:
    """Every URL the page asked for: HTTP requests and WebSocket connections."""

    urls: list[str] = field(default_factory=list)

    def outside_localhost(self) -> list[str]:
        return [u for u in self.urls
                if urlsplit(u).scheme not in {"data", "blob", "about"}
                and urlsplit(u).hostname not in LOCAL_HOSTS]
