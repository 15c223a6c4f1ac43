"""Helpers of the browser tests: a ``labd serve`` subprocess, polling with a deadline."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
]
TOKEN = "browser-test-token"
LABD = Path(sys.executable).with_name("labd")
LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]"}
VIEWPORT = {"width": 1440, "height": 1000}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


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


@dataclass
class Daemon:
    """One ``labd serve`` subprocess and an httpx client for its API."""

    port: int
    data_dir: Path
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    initial_controller: dict[str, Any] | None = None
    http: httpx.Client = field(init=False)

    def __post_init__(self) -> None:
        self.http = httpx.Client(base_url=self.url, timeout=5.0,
                                 headers={"Authorization": f"Bearer {TOKEN}"})

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        env = dict(os.environ, LABD_TOKEN=TOKEN, LABD_DATA_DIR=str(self.data_dir))
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [str(LABD), "serve", "--profile", "sim", "--host", "127.0.0.1",
                 "--port", str(self.port)],
                env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"labd serve exited with {self.proc.returncode}:\n{self.log()}")
            try:
                r = self.http.get("/api/status", timeout=1.0)
                if r.status_code == 200:
                    if self.initial_controller is None:
                        self.initial_controller = r.json()["controller"]
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        pytest.fail(f"labd serve did not answer GET /api/status in 30 s:\n{self.log()}")

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)  # uvicorn's graceful shutdown: the lifespan vents
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def status(self) -> dict[str, Any]:
        r = self.http.get("/api/status")
        r.raise_for_status()
        result: dict[str, Any] = r.json()
        return result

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
