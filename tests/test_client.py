"""labd.client against a real ``labd serve`` on the simulated profile (and a mock transport)."""

from __future__ import annotations

import ast
import asyncio
import contextlib
import gc
import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from served import TOKEN, Served, free_port

from labd.client import (
    FIGURE,
    AsyncLabdClient,
    LabdAPIError,
    LabdAuthError,
    LabdClient,
    LabdConnectionError,
    LabdStateError,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with Served(tmp_path_factory.mktemp("labd-data")) as daemon:
        yield daemon


@pytest.fixture
def lab(served: Served) -> Iterator[LabdClient]:
    """A client with write access, the daemon brought back to IDLE and not recording."""
    with LabdClient(served.url, token=TOKEN, name="test_client") as client:
        state = client.state()
        if state == "ESTOP":
            client.reset_estop()
        elif state != "IDLE":
            client.disarm()
        if client.status()["recording"] is not None:
            client.stop_run()
        client.set_setpoint(0.0)
        client.set_disturbance("none")
        yield client


def test_status_reports_the_simulated_rig(lab: LabdClient) -> None:
    status = lab.status()
    assert status["state"] == "IDLE" and status["simulated"] is True
    assert status["profile"] == "sim" and status["setpoint"]["theta_rad"] == 0.0


def test_arm_step_to_pi_over_2_and_settle(lab: LabdClient) -> None:
    assert lab.arm() in ("ARMED", "RUNNING")
    lab.wait_for_state("RUNNING", timeout_s=5)
    assert lab.set_setpoint(math.pi / 2)["theta_rad"] == pytest.approx(math.pi / 2)
    settle_s = lab.wait_until_settled(tolerance_rad=0.02, hold_s=0.5, timeout_s=20)
    assert 0.0 < settle_s < 20
    theta = lab.status()["measurement"]["theta_rad"]
    assert theta == pytest.approx(math.pi / 2, abs=0.03)
    assert lab.disarm() == "IDLE"


def test_writes_without_the_token_raise_an_auth_error_but_estop_works(
    served: Served, lab: LabdClient
) -> None:
    with LabdClient(served.url, token="", name="anonymous") as anonymous:
        with pytest.raises(LabdAuthError) as caught:
            anonymous.arm()
        assert caught.value.status_code == 401 and "token" in caught.value.message
        assert isinstance(caught.value, PermissionError) and isinstance(caught.value, LabdAPIError)
        assert anonymous.state() == "IDLE"
        assert anonymous.estop() == "ESTOP"
    assert lab.reset_estop() == "IDLE"


def test_invalid_input_names_the_field_and_changes_nothing(lab: LabdClient) -> None:
    with pytest.raises(LabdAPIError) as caught:
        lab.set_setpoint(10.0)
    assert caught.value.status_code == 422 and "theta_rad" in caught.value.message
    assert lab.status()["setpoint"]["theta_rad"] == 0.0


def test_a_refused_transition_carries_the_daemons_reason(lab: LabdClient) -> None:
    with pytest.raises(LabdAPIError) as caught:
        lab.disarm()  # from IDLE
    assert caught.value.status_code == 409 and "IDLE" in caught.value.message


def test_controller_changes_return_the_stability_warnings(lab: LabdClient) -> None:
    before = lab.status()["controller"]
    warnings = lab.set_controller("pid", Kp=0.2, Kv=0.05, Ki=10.0)
    assert isinstance(warnings, list) and all(isinstance(w, str) for w in warnings)
    assert lab.status()["controller"]["kind"] == "pid"
    with pytest.raises(LabdAPIError) as caught:
        lab.set_controller("compact", kv=-1.0)
    assert caught.value.status_code == 422
    lab.set_controller(before["kind"], **before["gains"])
    assert lab.status()["controller"]["gains"] == before["gains"]


def test_law_settings_go_with_the_gains_and_a_bad_one_changes_nothing(lab: LabdClient) -> None:
    before = lab.status()["controller"]
    assert before["settings"] == {"estimate_start": "bumpless"}
    lab.set_controller("compact", {"estimate_start": "zero"}, **before["gains"])
    zero = lab.status()["controller"]
    assert zero["settings"] == {"estimate_start": "zero"} and zero["gains"] == before["gains"]
    with pytest.raises(LabdAPIError) as caught:
        lab.set_controller("compact", {"estimate_start": "soon"}, **before["gains"])
    assert caught.value.status_code == 422 and "settings.estimate_start" in str(caught.value)
    assert lab.status()["controller"] == zero
    lab.set_controller(before["kind"], before["settings"], **before["gains"])
    assert lab.status()["controller"]["settings"] == before["settings"]


def test_waiting_on_a_halted_daemon_fails_fast(lab: LabdClient) -> None:
    lab.estop()
    with pytest.raises(LabdStateError, match="ESTOP"):
        lab.wait_for_state("RUNNING", timeout_s=5)
    with pytest.raises(LabdStateError):
        lab.wait_until_settled(timeout_s=5)
    lab.wait_for_state("ESTOP", timeout_s=1)
    assert lab.reset_estop() == "IDLE"


def test_waiting_times_out(lab: LabdClient) -> None:
    with pytest.raises(TimeoutError, match="IDLE"):
        lab.wait_for_state("RUNNING", timeout_s=0.2)
    lab.arm()
    lab.wait_for_state("RUNNING", timeout_s=5)
    lab.set_setpoint(0.4)
    with pytest.raises(TimeoutError, match="did not settle"):
        lab.wait_until_settled(tolerance_rad=1e-12, hold_s=1.0, timeout_s=0.3)


def test_a_recorded_run_yields_samples_and_events(served: Served, lab: LabdClient) -> None:
    run = lab.start_run(note="client test", operator="ci")
    assert run["status"] == "recording"
    lab.arm()
    lab.wait_for_state("RUNNING", timeout_s=5)
    lab.set_setpoint(math.pi / 8)
    lab.wait_until_settled(tolerance_rad=0.05, hold_s=0.3, timeout_s=20)
    assert lab.set_disturbance("tip_force", -0.002, onset_s=0.1)["kind"] == "tip_force"
    lab.set_disturbance("none", 0.0)
    done = lab.stop_run()
    assert done["id"] == run["id"] and done["status"] == "stopped"
    assert (served.data_dir / "runs" / run["id"] / "exit.json").is_file()
    assert run["id"] in [r["id"] for r in lab.runs()]
    assert lab.run(run["id"])["metadata"]["user"] == {"operator": "ci"}

    rows = lab.samples(run["id"])
    assert len(rows) == done["rows_written"] > 10
    assert all(isinstance(v, float) for v in rows[-1].values())
    assert "state" not in rows[0] and {"t", "theta", "theta_d", "u", "q1"} <= set(rows[0])
    assert rows[-1]["theta_d"] == pytest.approx(math.pi / 8)
    kinds = [(e["kind"], e["client"]) for e in lab.events(run["id"])]
    assert {"arm", "setpoint", "disturbance"} <= {k for k, _ in kinds}
    assert all("test_client" in c for k, c in kinds if k in ("arm", "setpoint"))


def test_a_daemon_stopped_by_sigterm_closes_its_run(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    with Served(tmp_path / "data") as daemon, LabdClient(daemon.url, token=TOKEN) as lab:
        run_id = lab.start_run()["id"]
        deadline = time.monotonic() + 20
        while lab.status()["recording"]["rows_written"] < 1:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert daemon.proc is not None
        daemon.proc.terminate()
        # uvicorn re-raises the signal it handled once shut down: -SIGTERM is a clean exit.
        assert daemon.proc.wait(15) in (0, -signal.SIGTERM)
    end = json.loads((tmp_path / "data" / "runs" / run_id / "exit.json").read_text())
    assert end["status"] == "daemon shutdown" and end["rows_written"] >= 1


def test_an_unknown_run_is_a_404(lab: LabdClient) -> None:
    with pytest.raises(LabdAPIError) as caught:
        lab.run("20200101T000000Z-0000")
    assert caught.value.status_code == 404
    with pytest.raises(LabdAPIError) as caught:
        lab.file("../../etc", "passwd")
    assert caught.value.status_code == 404


def test_no_daemon_is_a_connection_error() -> None:
    with LabdClient(f"http://127.0.0.1:{free_port()}") as nobody, \
            pytest.raises(LabdConnectionError, match="no labd at"):
        nobody.status()


def test_the_repeatability_example_runs(served: Served, lab: LabdClient) -> None:
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "repeatability.py"), "--url", served.url,
         "--repeats", "2", "--hold", "2.1"],
        capture_output=True, text=True, timeout=120, env={**os.environ, "LABD_TOKEN": TOKEN},
    )
    # Exit 1 means a deviation above the paper's 0.01 rad: two noisy repeats may do that.
    assert result.returncode in (0, 1), result.stdout + result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == "law compact kv=0.001 kp=1e-05 km=20 alpha=10 n=3 gamma=0"
    assert lines[1].startswith("run ") and "std theta(1 s)" in lines[2]
    table = [[float(x) for x in line.split()] for line in lines[3:5]]
    assert [row[0] for row in table] == pytest.approx([math.pi / 6, math.pi / 8], abs=1e-4)
    assert [row[1] for row in table] == [2, 2]
    assert all(0 <= std < 0.05 for row in table for std in row[2:])
    assert lines[5].startswith("paper: below 0.01 rad")
    run = lab.run(lines[1].split()[1])
    assert run["metadata"]["controller"]["kind"] == "compact" and run["status"] == "stopped"
    assert lab.state() == "IDLE"  # disarmed (vented) when the experiment ended


# -- without a daemon: the client's translation of replies -----------------------------------


def mock_client(status: int, body: object, content_type: str = "application/json") -> LabdClient:
    def reply(request: httpx.Request) -> httpx.Response:
        content = body if isinstance(body, bytes) else json.dumps(body).encode()
        return httpx.Response(status, content=content, headers={"content-type": content_type})

    return LabdClient(transport=httpx.MockTransport(reply), token="t")


@pytest.mark.parametrize(
    ("body", "message"),
    [({"detail": "arm needs IDLE"}, "arm needs IDLE"),
     ({"detail": {"field": "gains.kv", "message": "must be > 0"}}, "gains.kv: must be > 0"),
     ({"detail": [{"loc": ["body", "theta_rad"], "msg": "too large"}]}, "theta_rad: too large"),
     (b"Internal Server Error", "Internal Server Error")],
)
def test_error_replies_become_api_errors_with_the_daemons_message(
    body: object, message: str
) -> None:
    with mock_client(409, body) as client, pytest.raises(LabdAPIError) as caught:
        client.arm()
    assert caught.value.status_code == 409 and caught.value.message == message
    assert str(caught.value) == f"409: {message}"


def test_the_token_and_client_name_are_sent() -> None:
    seen: list[httpx.Request] = []

    def reply(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json={"setpoint": {"theta_rad": 0.5}})

    with LabdClient(token="secret", name="bench-script",
                    transport=httpx.MockTransport(reply)) as client:
        client.set_setpoint(0.5, ramp_s=1.0)
    (request,) = seen
    assert request.headers["authorization"] == "Bearer secret"
    assert request.headers["x-labd-client"] == "bench-script"
    assert json.loads(request.content) == {"theta_rad": 0.5, "ramp_s": 1.0}


def test_run_ids_are_escaped_into_one_path_segment() -> None:
    seen: list[str] = []

    def reply(request: httpx.Request) -> httpx.Response:
        seen.append(request.url.raw_path.decode())
        return httpx.Response(404, json={"detail": "no run"})

    with LabdClient(transport=httpx.MockTransport(reply)) as client, \
            pytest.raises(LabdAPIError):
        client.file("../x", "a/b")
    assert seen == ["/api/runs/..%2Fx/files/a%2Fb"]


def test_the_client_imports_nothing_below_labd_core() -> None:
    tree = ast.parse((ROOT / "labd" / "client.py").read_text())
    modules = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    modules |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert {m for m in modules if m and m.startswith("labd")} <= {"labd.core"}


SCRIPTING_GUIDE = ROOT / "docs" / "how-to" / "scripting.md"


def guide_example(heading: str, url: str) -> str:
    """The first Python block after ``heading`` in the scripting guide, pointed at ``url``."""
    guide = SCRIPTING_GUIDE.read_text()
    section = guide[guide.index(heading):]
    start = section.index("```python") + len("```python")
    return section[start:section.index("```\n", start)].replace('"http://127.0.0.1:8000"',
                                                                 repr(url))


def test_the_scripting_guides_blocking_example_runs(
    served: Served, lab: LabdClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("LABD_TOKEN", TOKEN)  # as the guide's reader has it
    code = guide_example("## A blocking script", served.url)
    namespace: dict[str, object] = {}
    exec(compile(code, str(SCRIPTING_GUIDE), "exec"), namespace)
    rows = namespace["rows"]
    assert isinstance(rows, list) and rows
    assert abs(rows[-1]["theta"] - math.pi / 8) < 0.05


# -- async client, telemetry, runs that cannot be left recording, open loop --------


async def test_the_async_client_follows_the_telemetry_tick_by_tick(
    served: Served, lab: LabdClient
) -> None:
    async with AsyncLabdClient(served.url, token=TOKEN, name="async-test") as alab:
        ticks = []
        async with contextlib.aclosing(alab.telemetry()) as telemetry:
            async for snapshot in telemetry:
                ticks.append(snapshot["tick"])
                if len(ticks) == 5:
                    break
        assert ticks == list(range(ticks[0], ticks[0] + 5))  # every tick, none skipped
        assert await alab.arm() in ("ARMED", "RUNNING")
        await alab.wait_for_state("RUNNING", timeout_s=5)
        await alab.set_setpoint(math.pi / 8)
        settle_s = await alab.wait_until_settled(tolerance_rad=0.03, hold_s=0.3, timeout_s=20)
        assert 0 < settle_s < 20
        status = await alab.status()
        assert abs(status["measurement"]["theta_rad"] - math.pi / 8) < 0.05
        assert await alab.disarm() == "IDLE"
        with pytest.raises(LabdStateError, match="ESTOP"):
            await alab.estop()
            await alab.wait_for_state("RUNNING", timeout_s=5)
        assert await alab.reset_estop() == "IDLE"


async def test_the_async_client_records_and_waits_for_the_figure(
    served: Served, lab: LabdClient
) -> None:
    async with AsyncLabdClient(served.url, token=TOKEN) as alab:
        async with alab.armed(), alab.recording(note="async run") as run:
            await alab.set_setpoint(0.2)
            await alab.wait_until_settled(tolerance_rad=0.05, hold_s=0.2, timeout_s=20)
        assert run["status"] == "stopped" and await alab.state() == "IDLE"
        done = await alab.wait_for_figure(run["id"], timeout_s=60)
        assert FIGURE in done["files"]
        assert (await alab.file(run["id"], FIGURE)).startswith(b"\x89PNG")
        assert len(await alab.samples(run["id"])) == run["rows_written"] > 0
        await alab.start_run(note="stopped and drawn in one call")
        async with contextlib.aclosing(alab.telemetry()) as telemetry:
            async for _tick in telemetry:  # a few ticks recorded (a figure needs rows)
                if (await alab.status())["recording"]["rows_written"] >= 3:
                    break
        finished = await alab.stop_run(wait_for_figure_s=60)
        assert FIGURE in finished["files"]


async def test_closing_the_async_client_answers_the_requests_in_flight_and_leaks_no_socket(
    served: Served, lab: LabdClient
) -> None:
    gc.collect()  # what earlier tests left behind is not this test's
    alab = AsyncLabdClient(served.url, token=TOKEN)
    requests = [asyncio.create_task(alab.status()) for _ in range(3)]
    await asyncio.sleep(0)  # one turn of the loop, not a wait: each request is now connecting
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        await alab.close()
        statuses = await asyncio.gather(*requests)
        gc.collect()
    assert [status["state"] for status in statuses] == ["IDLE"] * 3
    assert [str(w.message) for w in caught if issubclass(w.category, ResourceWarning)] == []
    with pytest.raises(RuntimeError, match="closed"):
        await alab.status()


def test_a_block_that_raises_leaves_no_run_recording_and_the_robot_vented(
    lab: LabdClient
) -> None:
    with pytest.raises(ZeroDivisionError), lab.armed(), lab.recording(note="fails") as run:
        lab.set_setpoint(0.3)
        1 / 0  # noqa: B018  a script's bug, mid-run
    status = lab.status()
    assert status["recording"] is None and status["state"] == "IDLE"
    assert status["command"]["pressures_bar"] == [0.0, 0.0, 0.0]
    assert run["status"] == "stopped" and lab.run(run["id"])["status"] == "stopped"


def test_waiting_for_the_figure_of_a_run_still_recording_fails_fast(lab: LabdClient) -> None:
    run = lab.start_run(note="figure")
    with pytest.raises(LabdStateError, match="still recording"):
        lab.wait_for_figure(run["id"], timeout_s=30)
    lab.stop_run()


def test_open_loop_pressures_reach_the_chambers_only_while_running(lab: LabdClient) -> None:
    before = lab.status()["controller"]
    try:
        warnings = lab.set_controller("open_loop", p1=3.0)
        assert any("p1 = 3 bar" in w and "clamped" in w for w in warnings)
        assert lab.status()["command"]["pressures_bar"] == [0.0, 0.0, 0.0]  # IDLE: vented
        with lab.armed():
            deadline = time.monotonic() + 5
            while lab.status()["command"]["pressures_bar"] != [0.0, 2.5, 0.0]:
                assert time.monotonic() < deadline, lab.status()["command"]
                time.sleep(0.05)  # polling the daemon's state, bounded by the deadline
        assert lab.status()["command"]["pressures_bar"] == [0.0, 0.0, 0.0]
        with pytest.raises(LabdAPIError) as caught:
            lab.set_controller("open_loop", p0=-1.0)
        assert caught.value.status_code == 422 and "gains.p0" in caught.value.message
        assert lab.status()["controller"]["gains"] == {"p0": 0.0, "p1": 3.0, "p2": 0.0}
    finally:
        lab.set_controller(before["kind"], **before["gains"])


def _labd(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, *args: str,
          url: str, token: str | None = TOKEN) -> tuple[int, str, str]:
    """``labd ARGS --url URL`` (its main, in this process: a subprocess costs seconds here)."""
    from labd.cli import main

    monkeypatch.delenv("LABD_URL", raising=False)
    if token is None:
        monkeypatch.delenv("LABD_TOKEN", raising=False)
    else:
        monkeypatch.setenv("LABD_TOKEN", token)
    code = main([*args, "--url", url])
    out, err = capsys.readouterr()
    return code, out, err


def test_status_arm_disarm_estop_and_runs_on_the_command_line(
    served: Served, lab: LabdClient, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
) -> None:
    def labd(*args: str, token: str | None = TOKEN, url: str = served.url) -> tuple[int, str, str]:
        return _labd(capsys, monkeypatch, *args, url=url, token=token)

    code, out, _ = labd("status")
    assert code == 0 and json.loads(out)["state"] == "IDLE"
    assert labd("arm", "--wait")[:2] == (0, "RUNNING\n")
    assert lab.state() == "RUNNING"
    assert labd("disarm")[:2] == (0, "IDLE\n")
    code, out, err = labd("disarm")
    assert code == 1 and out == "" and err.startswith("labd disarm: 409 ") and "IDLE" in err
    assert len(err.strip().splitlines()) == 1
    nobody = tmp_path / "runtime"  # no runtime file of labd serve: no token to be found
    nobody.mkdir(mode=0o700)
    monkeypatch.setenv("LABD_RUNTIME_DIR", str(nobody))
    code, _, err = labd("arm", token=None)
    assert code == 1 and "401" in err and "no token was sent" in err and lab.state() == "IDLE"
    code, out, _ = labd("estop", token=None)
    assert code == 0 and out.startswith(f"ESTOP: labd at {served.url} vented through ")
    assert lab.reset_estop() == "IDLE"
    run = lab.start_run(note="listed")
    lab.stop_run()
    _, out, _ = labd("runs")
    line = next(row for row in out.splitlines() if row.startswith(run["id"]))
    assert "stopped" in line and line.endswith("listed")
    assert run["id"] in [r["id"] for r in json.loads(labd("runs", "--json")[1])]
    code, _, err = labd("status", url=f"http://127.0.0.1:{free_port()}")
    assert code == 1 and "no labd at" in err


def test_the_scripting_guides_async_example_runs(
    served: Served, lab: LabdClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("LABD_TOKEN", TOKEN)
    code = guide_example("## An async script", served.url)
    namespace: dict[str, object] = {}
    exec(compile(code, str(SCRIPTING_GUIDE), "exec"), namespace)
    assert lab.state() == "IDLE" and lab.status()["recording"] is None
    newest = lab.runs()[0]
    assert newest["note"] == "async step" and newest["status"] == "stopped"
