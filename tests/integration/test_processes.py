"""`labd serve` as two processes: what each does when the other is gone, and `labd estop`.

Every test runs a real `labd serve` (supervisor, control process, API process) on loopback.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from processes import alive, children, command_line, descendants
from served import LABD, Served


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    with Served(tmp_path / "data") as daemon:
        yield daemon


def pids(daemon: Served) -> tuple[int, int]:
    status = daemon.status()
    return status["control"]["pid"], status["api"]["pid"]


def running(daemon: Served) -> dict:
    assert daemon.http.post("/api/arm").status_code == 200
    return daemon.wait(lambda s: s["state"] == "RUNNING", 5, "RUNNING")


def wait_for_status(daemon: Served, predicate, timeout_s: float, what: str) -> dict:
    """Like Served.wait, but riding out the 503s and refused connections of a restart."""
    deadline = time.monotonic() + timeout_s
    last: object = None
    while time.monotonic() < deadline:
        try:
            reply = daemon.http.get("/api/status", timeout=2.0)
            last = reply.json()
            if reply.status_code == 200 and predicate(last):
                return last
        except (httpx.TransportError, ValueError) as exc:
            last = exc
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; last {last}")


def test_the_loop_and_the_web_server_are_two_processes_under_labd_serve(served) -> None:
    control, api = pids(served)
    assert served.proc is not None
    assert control != api
    assert sorted(children(served.proc.pid)) == sorted([control, api])
    assert "labd.daemon control" in command_line(control)
    assert "labd.daemon api" in command_line(api)
    status = served.status()
    assert status["timing"]["ticks"] > 0 and status["state"] == "IDLE"


def test_labd_estop_vents_through_the_control_socket_while_the_api_is_frozen(served) -> None:
    running(served)
    _, api = pids(served)
    os.kill(api, signal.SIGSTOP)  # the web side wedged: no HTTP request is answered
    try:
        with pytest.raises(httpx.TimeoutException):
            served.http.post("/api/estop", timeout=0.5)
        result = subprocess.run([str(LABD), "estop", "--data-dir", str(served.data_dir)],
                                capture_output=True, text=True, timeout=30)
        assert result.returncode == 0, result.stderr
        assert "ESTOP" in result.stdout
    finally:
        os.kill(api, signal.SIGCONT)
    status = wait_for_status(served, lambda s: s["state"] == "ESTOP", 10, "ESTOP")
    assert status["command"]["pressures_bar"] == [0.0, 0.0, 0.0]


def test_the_estop_port_vents_over_http_while_the_api_is_frozen(served) -> None:
    door_url = served.status()["estop_url"]
    assert door_url.startswith("http://127.0.0.1:") and door_url.endswith("/api/estop")
    assert f"POST {door_url}" in served.log()  # the banner says where it is
    running(served)
    _, api = pids(served)
    os.kill(api, signal.SIGSTOP)
    try:
        reply = httpx.post(door_url, timeout=5.0)  # a plain HTTP client, no token
        assert reply.status_code == 200 and reply.json()["state"] == "ESTOP"
    finally:
        os.kill(api, signal.SIGCONT)
    status = wait_for_status(served, lambda s: s["state"] == "ESTOP", 10, "ESTOP")
    assert status["command"]["pressures_bar"] == [0.0, 0.0, 0.0]


def test_labd_estop_says_so_when_no_daemon_serves_the_folder(tmp_path) -> None:
    result = subprocess.run([str(LABD), "estop", "--data-dir", str(tmp_path)],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 1
    assert "no labd control process" in result.stderr and "Traceback" not in result.stderr


def test_losing_the_api_process_while_running_is_a_fault_that_vents(served) -> None:
    running(served)
    control, api = pids(served)
    os.kill(api, signal.SIGKILL)
    status = wait_for_status(served, lambda s: s["api"]["pid"] != api, 60,
                             "a new API process")
    assert status["control"]["pid"] == control  # the loop went on in its own process
    assert status["state"] == "FAULT"
    assert "API process lost" in status["fault"]
    assert status["command"]["pressures_bar"] == [0.0, 0.0, 0.0]
    assert served.http.post("/api/disarm").status_code == 200
    running(served)  # and it runs again after disarm + arm, as after any fault


def test_losing_the_control_process_restarts_it_idle_and_says_so(served) -> None:
    running(served)
    control, api = pids(served)
    os.kill(control, signal.SIGKILL)
    status = wait_for_status(served, lambda s: s["control"]["pid"] != control, 60,
                             "a new control process")
    assert status["api"]["pid"] == api
    assert status["state"] == "IDLE"  # never back into actuation by itself
    assert status["command"]["pressures_bar"] == [0.0, 0.0, 0.0]
    reasons = [f["reason"] for f in status["faults"]]
    assert any("control process ended unexpectedly (killed by SIGKILL)" in r for r in reasons)
    running(served)
    # The new control process has its own e-stop port (a free one), said and served.
    assert f"the e-stop port is now {status['estop_url']}" in served.log()
    reply = httpx.post(status["estop_url"], timeout=5.0)
    assert reply.status_code == 200 and reply.json()["state"] == "ESTOP"


def test_killing_labd_serve_leaves_no_process_behind(served) -> None:
    assert served.proc is not None
    below = descendants(served.proc.pid)
    assert len(below) >= 2
    served.kill()
    deadline = time.monotonic() + 10
    while any(alive(p) for p in below) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in below if alive(p)], [command_line(p) for p in below]


def test_a_second_daemon_on_the_same_data_folder_refuses_to_start(served) -> None:
    other = subprocess.run([str(LABD), "serve", "--no-viz", "--port", "1"],
                           env={**os.environ, "LABD_DATA_DIR": str(served.data_dir),
                                "LABD_TOKEN": "x"},
                           capture_output=True, text=True, timeout=60)
    assert other.returncode != 0
    assert "control.sock" in other.stderr or "data folder" in other.stderr, other.stderr
    assert "Traceback" not in other.stderr
    assert served.status()["state"] == "IDLE"  # the first one is untouched


def test_a_busy_port_is_one_clear_line(served, tmp_path) -> None:
    result = subprocess.run([sys.executable, "-m", "labd", "serve", "--no-viz", "--port",
                             str(served.port)],
                            env={**os.environ, "LABD_DATA_DIR": str(tmp_path / "other"),
                                 "LABD_TOKEN": "x"},
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    assert f"port {served.port}" in result.stderr and "in use" in result.stderr
    assert "Traceback" not in result.stderr and "dashboard" not in result.stdout


def test_a_device_that_cannot_be_opened_is_one_clear_line(tmp_path) -> None:
    if Path("/dev/ttyACM0").exists():
        pytest.skip("this machine has a /dev/ttyACM0")
    result = subprocess.run([str(LABD), "serve", "--profile", "garriga2018", "--no-viz",
                             "--port", "0"],
                            env={**os.environ, "LABD_DATA_DIR": str(tmp_path), "LABD_TOKEN": "x"},
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    lines = [line for line in result.stderr.splitlines() if line.startswith("labd serve:")]
    assert len(lines) == 1 and "/dev/ttyACM0" in lines[0], result.stderr
    assert "Traceback" not in result.stderr and "dashboard" not in result.stdout


def test_an_ipv6_host_gets_a_valid_url_in_the_banner(tmp_path) -> None:
    daemon = Served(tmp_path / "data", extra_args=("--host", "::1"))
    daemon.http = httpx.Client(base_url=f"http://[::1]:{daemon.port}", timeout=5.0,
                               headers={"Authorization": f"Bearer {daemon.token}"})
    with daemon:
        assert f"dashboard http://[::1]:{daemon.port}/ " in daemon.log()
