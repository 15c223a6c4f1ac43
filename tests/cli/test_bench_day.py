"""A bench day from the shell: `labd` commands against a real `labd serve --profile sim`.

Every command runs as a user's shell runs it (the installed `labd` script, in a folder of its
own, with neither LABD_URL nor LABD_TOKEN set): it finds the daemon and its token in the
runtime file `labd serve` leaves for its user. The daemon's own status, read over HTTP with
the token, is the independent check of what each command did.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from served import LABD, TOKEN, Served, free_port


@pytest.fixture(scope="module")
def runtime(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("runtime")


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory, runtime: Path) -> Iterator[Served]:
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("LABD_RUNTIME_DIR", str(runtime))  # the daemon's user's runtime folder
        daemon = Served(tmp_path_factory.mktemp("bench-day") / "data")
        with daemon:
            yield daemon


@pytest.fixture
def idle(served: Served) -> Served:
    """The daemon, IDLE with no run recording, whatever the test before left."""
    status = served.status()
    if status["recording"] is not None:
        served.http.post("/api/runs/current/stop").raise_for_status()
    if status["state"] == "ESTOP":
        served.http.post("/api/estop/reset").raise_for_status()
    elif status["state"] != "IDLE":
        served.http.post("/api/disarm").raise_for_status()
    return served


def labd(*args: str, runtime: Path, cwd: Path, **env: str) -> subprocess.CompletedProcess[str]:
    """``labd ARGS`` as this user's shell runs it in ``cwd``: no LABD_URL, no LABD_TOKEN."""
    environment = {k: v for k, v in os.environ.items()
                   if k not in ("LABD_URL", "LABD_TOKEN", "LABD_DATA_DIR")}
    environment.update(LABD_RUNTIME_DIR=str(runtime), **env)
    return subprocess.run([str(LABD), *args], cwd=cwd, env=environment, capture_output=True,
                          text=True, timeout=60)


def test_the_daemon_leaves_its_address_and_token_for_its_user_alone(
        served: Served, runtime: Path) -> None:
    records = list(runtime.glob("serve-*.json"))
    assert len(records) == 1
    record = json.loads(records[0].read_text())
    assert record["url"] == served.url and record["token"] == TOKEN
    assert record["control_socket"] == str((served.data_dir / "control.sock").absolute())
    assert record["estop_url"] == served.status()["estop_url"]
    assert stat.S_IMODE(records[0].stat().st_mode) == 0o600
    assert stat.S_IMODE(runtime.stat().st_mode) & 0o077 == 0
    assert str(records[0]) in served.log()  # the banner says where


def test_a_bench_day_from_the_shell(idle: Served, runtime: Path, tmp_path: Path) -> None:
    def run(*args: str) -> str:
        result = labd(*args, runtime=runtime, cwd=tmp_path)
        assert result.returncode == 0, (args, result.stderr)
        return result.stdout

    assert json.loads(run("status"))["state"] == "IDLE"
    law = json.loads(run("controller", "pid", "--gain", "Kp=0.25", "--gain", "Kv=0.04",
                         "--gain", "Ki=0.1"))
    assert law["kind"] == "pid" and law["gains"]["Kp"] == pytest.approx(0.25)
    assert idle.status()["controller"]["gains"]["Ki"] == pytest.approx(0.1)
    run("controller", "pid", "--gain", "Kp=0.3")  # one gain changed, the others kept
    gains = idle.status()["controller"]["gains"]
    assert gains["Kp"] == pytest.approx(0.3) and gains["Ki"] == pytest.approx(0.1)
    assert run("arm", "--wait").strip() == "RUNNING"
    held = json.loads(run("setpoint", "0.3", "--phi", "0.5", "--ramp", "0.4"))
    assert held == {"theta_rad": 0.3, "phi_rad": 0.5, "ramp_s": 0.4}
    assert idle.status()["setpoint"]["theta_rad"] == pytest.approx(0.3)
    run_id = run("record", "start", "--note", "bench day").strip()
    assert idle.status()["recording"]["id"] == run_id
    idle.wait(lambda s: s["recording"]["rows_written"] > 0, 10, "a row recorded")
    stopped = run("record", "stop")
    assert stopped.startswith(f"{run_id} (") and "rows)" in stopped
    assert idle.status()["recording"] is None
    line = next(row for row in run("runs").splitlines() if row.startswith(run_id))
    assert line.endswith("bench day")
    vented = run("estop")
    assert vented.startswith("ESTOP: ") and "through the control socket" in vented
    # Vented past the API: its status shows the latch from the control process's next push.
    status = idle.wait(lambda s: s["state"] == "ESTOP", 5.0, "the e-stop in the status")
    assert status["command"]["pressures_bar"] == [0.0] * 3
    assert run("estop", "reset").strip() == "IDLE"
    assert idle.status()["state"] == "IDLE"


def test_the_law_reply_carries_the_daemons_warnings_to_stderr(
        idle: Served, runtime: Path, tmp_path: Path) -> None:
    result = labd("controller", "open_loop", "--gain", "p0=10", runtime=runtime, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["kind"] == "open_loop"
    warnings = idle.status()["controller"]["warnings"]
    assert any("p0 = 10 bar is above" in w for w in warnings)
    assert all(f"labd controller: warning: {w}" in result.stderr for w in warnings)


def test_bad_arguments_and_refusals_change_nothing(idle: Served, runtime: Path,
                                                   tmp_path: Path) -> None:
    before = idle.status()
    result = labd("controller", "pid", "--gain", "Kp=fast", runtime=runtime, cwd=tmp_path)
    assert result.returncode == 2 and "Kp=fast: not a number" in result.stderr
    result = labd("controller", "pid", "--gain", "Kq=1", runtime=runtime, cwd=tmp_path)
    assert result.returncode == 1 and "422" in result.stderr and "Kq" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    result = labd("setpoint", "5.0", runtime=runtime, cwd=tmp_path)
    assert result.returncode == 1 and "422" in result.stderr and "theta_rad" in result.stderr
    result = labd("record", "stop", runtime=runtime, cwd=tmp_path)
    assert result.returncode == 1 and "409" in result.stderr and "no run" in result.stderr
    after = idle.status()
    assert after["controller"] == before["controller"]
    assert after["setpoint"] == before["setpoint"] and after["recording"] is None


def test_a_refused_token_says_where_the_token_came_from(idle: Served, runtime: Path,
                                                        tmp_path: Path) -> None:
    result = labd("arm", runtime=runtime, cwd=tmp_path, LABD_TOKEN="stale")
    assert result.returncode == 1
    assert "401" in result.stderr and "came from $LABD_TOKEN" in result.stderr
    result = labd("arm", "--token", "typo", runtime=runtime, cwd=tmp_path)
    assert result.returncode == 1 and "came from --token" in result.stderr
    nobody = tmp_path / "no-runtime-file"
    nobody.mkdir(mode=0o700)
    result = labd("arm", "--url", idle.url, runtime=nobody, cwd=tmp_path)
    assert result.returncode == 1
    assert "no token was sent" in result.stderr and "--token" in result.stderr
    assert "LABD_TOKEN" in result.stderr and str(nobody) in result.stderr
    assert idle.status()["state"] == "IDLE"


def test_labd_estop_finds_the_daemon_from_another_working_copy(
        idle: Served, runtime: Path, tmp_path: Path) -> None:
    # Another checkout of labd, with a data folder of its own whose daemon is gone: the
    # socket file is still there, and nothing listens on it.
    other = tmp_path / "other-clone"
    (other / "data").mkdir(parents=True)
    (other / "pyproject.toml").write_text('[project]\nname = "labd"\n')
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(other / "data" / "control.sock"))
    stale.close()
    for folder in (other, other / "data", Path(tmp_path.anchor)):
        result = labd("estop", runtime=runtime, cwd=folder)
        assert result.returncode == 0, result.stderr
        socket_path = idle.data_dir.absolute() / "control.sock"
        assert result.stdout.startswith("ESTOP: ") and str(socket_path) in result.stdout
        # The API serves the control process's newest status: it shows the latch a tick later.
        status = idle.wait(lambda s: s["state"] == "ESTOP", 5.0, "the e-stop in the status")
        assert status["command"]["pressures_bar"] == [0.0] * 3
        idle.http.post("/api/estop/reset").raise_for_status()


def _doctored(runtime: Path, into: Path, **changes: str) -> Path:
    """A copy of the daemon's runtime file with some of its ways in broken."""
    record_path = next(runtime.glob("serve-*.json"))
    record = {**json.loads(record_path.read_text()), **changes}
    into.mkdir(mode=0o700, exist_ok=True)
    (into / record_path.name).write_text(json.dumps(record))
    return into


def test_labd_estop_falls_back_to_the_door_then_to_the_api(idle: Served, runtime: Path,
                                                           tmp_path: Path) -> None:
    nowhere = str(tmp_path / "gone.sock")
    door = _doctored(runtime, tmp_path / "door", control_socket=nowhere)
    result = labd("estop", runtime=door, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "through the e-stop port http://127.0.0.1:" in result.stdout
    assert f"the control socket {nowhere}" in result.stderr  # what failed, and why
    idle.wait(lambda s: s["state"] == "ESTOP", 5.0, "the door's e-stop in the status")
    idle.http.post("/api/estop/reset").raise_for_status()

    closed = f"http://127.0.0.1:{free_port()}/api/estop"
    api = _doctored(runtime, tmp_path / "api", control_socket=nowhere, estop_url=closed)
    result = labd("estop", runtime=api, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"through the API {idle.url}/api/estop" in result.stdout
    assert idle.status()["state"] == "ESTOP"
    idle.http.post("/api/estop/reset").raise_for_status()

    dead = _doctored(runtime, tmp_path / "dead", control_socket=nowhere, estop_url=closed,
                     url=f"http://127.0.0.1:{free_port()}")
    result = labd("estop", runtime=dead, cwd=tmp_path)
    assert result.returncode == 1 and result.stdout == ""
    assert "NOT VENTED" in result.stderr and "Traceback" not in result.stderr
    assert idle.status()["state"] == "IDLE"


def test_labd_estop_without_any_daemon_says_nothing_vented(tmp_path: Path) -> None:
    empty = tmp_path / "runtime"
    empty.mkdir(mode=0o700)
    nobody = f"http://127.0.0.1:{free_port()}"
    result = labd("estop", runtime=empty, cwd=tmp_path, LABD_URL=nobody)
    assert result.returncode == 1 and "NOT VENTED" in result.stderr
    result = labd("estop", "--data-dir", str(tmp_path), runtime=empty, cwd=tmp_path)
    assert result.returncode == 1 and str(tmp_path / "control.sock") in result.stderr


def test_labd_estop_with_a_long_data_folder_finds_its_short_socket(tmp_path: Path) -> None:
    deep = tmp_path / ("d" * 60) / ("e" * 60) / "data"  # past a Unix socket's address length
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("LABD_RUNTIME_DIR", str(tmp_path / "its-runtime"))
        with Served(deep) as daemon:
            elsewhere = tmp_path / "other-runtime"
            elsewhere.mkdir(mode=0o700)  # no runtime file: the socket is found by the folder
            result = labd("estop", "--data-dir", str(deep), runtime=elsewhere, cwd=tmp_path)
            assert result.returncode == 0, result.stderr
            assert "through the control socket" in result.stdout
            # Vented past the API: its status shows the latch from the control process's next push.
            daemon.wait(lambda s: s["state"] == "ESTOP", 5.0, "the e-stop in the status")


def test_identify_takes_url_as_the_other_commands_do(idle: Served, runtime: Path,
                                                     tmp_path: Path) -> None:
    idle.http.post("/api/arm").raise_for_status()
    for form in (["--url", idle.url], [idle.url]):
        result = labd("identify", *form, "--stiffness", "0.004", runtime=runtime, cwd=tmp_path)
        assert result.returncode == 1 and "starts from IDLE" in result.stderr, result.stderr
    result = labd("identify", idle.url, "--url", "http://127.0.0.1:1", "--stiffness", "0.004",
                  runtime=runtime, cwd=tmp_path)
    assert result.returncode == 2 and "two daemons named" in result.stderr


def test_a_command_that_finds_no_daemon_says_where_the_address_came_from(tmp_path: Path) -> None:
    empty = tmp_path / "runtime"
    empty.mkdir(mode=0o700)
    nobody = f"http://127.0.0.1:{free_port()}"
    result = labd("status", runtime=empty, cwd=tmp_path, LABD_URL=nobody)
    assert result.returncode == 1 and f"no labd at {nobody}" in result.stderr
    assert "came from $LABD_URL" in result.stderr and "Traceback" not in result.stderr


UNSTABLE_PID = ("controller", "pid", "--gain", "Kp=1e-2", "--gain", "Kv=0", "--gain", "Ki=0")


def test_unstable_gains_while_running_are_refused_until_forced(
        idle: Served, runtime: Path, tmp_path: Path) -> None:
    def labd_here(*args: str) -> subprocess.CompletedProcess[str]:
        return labd(*args, runtime=runtime, cwd=tmp_path)

    assert labd_here("arm", "--wait").stdout.strip() == "RUNNING"
    before = idle.status()["controller"]
    refused = labd_here(*UNSTABLE_PID)
    assert refused.returncode == 1 and len(refused.stderr.strip().splitlines()) == 1
    assert refused.stderr.startswith("labd controller: 409 refused while RUNNING: closed loop "
                                     "unstable:")
    assert "mode growing by" in refused.stderr and "--force" in refused.stderr
    assert idle.status()["controller"] == before

    check = labd_here(*UNSTABLE_PID, "--check")
    assert check.returncode == 0, check.stderr
    verdict = json.loads(check.stdout)
    assert verdict["refused"] is True and "mode growing by" in verdict["verdict"]
    assert idle.status()["controller"] == before

    forced = labd_here(*UNSTABLE_PID, "--force")
    assert forced.returncode == 0, forced.stderr
    assert "labd controller: warning: closed loop unstable" in forced.stderr
    assert json.loads(forced.stdout)["gains"]["Kp"] == pytest.approx(1e-2)
    assert idle.status()["controller"]["gains"]["Kp"] == pytest.approx(1e-2)


def test_unstable_gains_when_idle_apply_with_the_verdict_as_a_warning(
        idle: Served, runtime: Path, tmp_path: Path) -> None:
    result = labd(*UNSTABLE_PID, runtime=runtime, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "labd controller: warning: closed loop unstable" in result.stderr
    assert idle.status()["controller"]["gains"]["Kp"] == pytest.approx(1e-2)
