"""``labd identify`` against a real daemon on the sim profile, and ``labd export`` of its runs.

The identification's open-loop runs (statics and steps) are recorded by the daemon; the sim
profile's own moment_per_bar_n_m and damping are what it must find. The export of those runs
is read back with the ``mcap`` library.

The shipped sim profile has the paper's 10 ms regulators. Fitted with the chain's
own dynamics, identify finds D0 there too (3.03e-5 +- 0.13e-5 for 3e-5, by hand), but the
tracker's noise leaves a standard error of about 4 %; behind 50 ms regulators it is about 2 %,
so the test runs the same profile with 50 ms, where its 3 % bound on the error means something.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from served import TOKEN, Served

from labd.client import FIGURE, LabdClient
from labd.profiles import parse_profile, resolve_profile

pytestmark = pytest.mark.timeout(300)
SIM_TEXT = resolve_profile("sim").read_text(encoding="utf-8")
SLOW_REGULATORS = re.sub(r"(?m)^regulator_lag_s = .*$", "regulator_lag_s = 0.05", SIM_TEXT)
SIM = parse_profile(tomllib.loads(SLOW_REGULATORS), "sim_slow_regulators.toml")


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    folder = tmp_path_factory.mktemp("identify-profile")
    (folder / "sim.toml").write_text(SLOW_REGULATORS, encoding="utf-8")  # still "sim"
    with Served(tmp_path_factory.mktemp("identify-data"),
                profile=str(folder / "sim.toml")) as daemon:
        yield daemon


@pytest.fixture(scope="module")
def identified(served: Served) -> dict[str, Any]:
    with LabdClient(served.url, token=TOKEN) as lab:
        lab.set_controller("pid", Kp=0.002, Kv=0.0001, Ki=0.01)  # restored afterwards
    result = subprocess.run(
        [sys.executable, "-m", "labd", "identify", served.url, "--stiffness",
         str(SIM.plant.stiffness_n_m_per_rad), "--levels", "1,2", "--repeats", "3"],
        capture_output=True, text=True, timeout=240, env={**os.environ, "LABD_TOKEN": TOKEN})
    assert result.returncode == 0, result.stderr
    found: dict[str, Any] = json.loads(result.stdout)
    return found


def test_identify_recovers_the_sim_profiles_calibration_and_damping(
    identified: dict[str, Any]
) -> None:
    c, damping = identified["moment_per_bar_n_m"], identified["damping_n_m_s_per_rad"]
    assert c == pytest.approx(SIM.actuation.moment_per_bar_n_m, rel=0.02)
    # The step fit's model is the sim's chain, linearised at rest: without noise it is within
    # 0.3 % at any lag (tests/cli/test_identification_lags.py); the tracker's noise adds
    # about 2 % (one standard error, which the fit reports) with these three repeats.
    error = identified["damping_standard_error_n_m_s_per_rad"]
    assert 0 < error < 0.03 * SIM.plant.damping_n_m_s_per_rad
    assert abs(damping - SIM.plant.damping_n_m_s_per_rad) < \
        3 * error + 0.003 * SIM.plant.damping_n_m_s_per_rad
    assert identified["steps"]["regulator_lag_s"] == pytest.approx(
        SIM.emulator.regulator_lag_s, rel=0.05)
    statics = identified["statics"]
    assert statics["rms_residual_rad"] < 0.005 and len(statics["points"]) >= 6
    assert all(p["residual_rad"] is not None for p in statics["points"])
    assert identified["steps"]["steps"] >= 6 and identified["steps"]["rms_residual_rad"] < 0.01
    fragment = identified["profile_fragment"]
    assert "[actuation]\nmoment_per_bar_n_m = " in fragment and "damping_n_m_s_per_rad" in fragment


def test_identify_leaves_the_daemon_idle_with_its_law(
    served: Served, identified: dict[str, Any]
) -> None:
    with LabdClient(served.url, token=TOKEN) as lab:
        status = lab.status()
        assert status["state"] == "IDLE" and status["recording"] is None
        assert status["controller"]["kind"] == "pid"
        kinds = {e["detail"].get("kind") for e in lab.events(identified["statics"]["run"])
                 if e["kind"] == "controller"}
        assert kinds == {"open_loop"}


def test_identify_refuses_a_daemon_that_is_not_idle(served: Served) -> None:
    with LabdClient(served.url, token=TOKEN) as lab:
        lab.estop()
        try:
            result = subprocess.run(
                [sys.executable, "-m", "labd", "identify", served.url, "--stiffness", "0.004"],
                capture_output=True, text=True, timeout=120,
                env={**os.environ, "LABD_TOKEN": TOKEN})
        finally:
            lab.reset_estop()
    assert result.returncode == 1 and "ESTOP" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_export_writes_mcap_that_the_mcap_library_reads(
    served: Served, identified: dict[str, Any], tmp_path: Path
) -> None:
    run_id = identified["steps"]["run"]
    with LabdClient(served.url, token=TOKEN) as lab:
        run = lab.wait_for_figure(run_id, timeout_s=90)
        rows = lab.samples(run_id)
        events = lab.events(run_id)
    out = tmp_path / "steps.mcap"
    result = subprocess.run(
        [sys.executable, "-m", "labd", "export", run_id, "--mcap", str(out),
         "--data-dir", str(served.data_dir)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr

    with out.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        ticks, logs = [], []
        for schema, channel, message in reader.iter_messages(topics=["/labd/tick"]):
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            ticks.append((schema, message.log_time, json.loads(message.data)))
        for schema, channel, _, log in reader.iter_decoded_messages(topics=["/labd/events"]):
            assert schema is not None and schema.encoding == "protobuf"
            assert channel.message_encoding == "protobuf"
            logs.append((schema, log))
        attachments = {a.name: a for a in reader.iter_attachments()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(ticks) == len(rows) == run["rows_written"]
    schema = json.loads(ticks[0][0].data)
    assert schema["properties"]["pressures_bar"]["type"] == "array"
    times = [t for _, t, _ in ticks]
    assert times == sorted(times)
    assert (times[-1] - times[0]) / 1e9 == pytest.approx(rows[-1]["t"] - rows[0]["t"], abs=1e-6)
    first = ticks[0][2]
    assert first["theta"] == pytest.approx(rows[0]["theta"])
    assert first["pressures_bar"] == [rows[0][f"pressures_bar.{i}"] for i in range(3)]
    assert first["state"] == "RUNNING" and first["controller"] == "open_loop"
    assert ticks[-1][2]["tick"] - first["tick"] == len(rows) - 1
    assert [m.message.split(":")[0] for _, m in logs] == [e["kind"] for e in events]
    assert logs[0][0].name == "foxglove.Log"
    assert all(m.level in (2, 3, 4) for _, m in logs)
    assert attachments[FIGURE].media_type == "image/png"
    assert attachments[FIGURE].data.startswith(b"\x89PNG")
    assert json.loads(attachments["metadata.json"].data)["id"] == run_id
    assert metadata["labd.run"]["id"] == run_id and metadata["labd.run"]["profile"] == "sim"


def test_export_of_an_unknown_run_says_so(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "labd", "export", "20200101T000000Z-0000", "--mcap",
         str(tmp_path / "x.mcap"), "--data-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "no run" in result.stderr
    assert not (tmp_path / "x.mcap").exists()
