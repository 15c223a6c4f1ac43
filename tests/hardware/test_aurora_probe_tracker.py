"""``labd probe-tracker`` against the emulator over a pty (called through its own ``register``)."""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import tty
from pathlib import Path

import pytest
import serial

from labd.cli import _probe_tracker
from labd.emulators import AuroraEmulator, AuroraEmulatorConfig, sensor_pose_from_bending
from labd.hardware.aurora import encode_command

POSE = sensor_pose_from_bending(math.radians(35.0), math.radians(-70.0), (5.0, 5.0, -200.0))
QUICK = AuroraEmulatorConfig(time_scale=0.05)


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="labd")
    _probe_tracker.register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["probe-tracker", *argv])


def _run(argv: list[str]) -> tuple[int, list[dict[str, object]], str]:
    args = _parse(argv)
    out, err = io.StringIO(), io.StringIO()
    code = args.handler(args, out, err)
    return code, [json.loads(line) for line in out.getvalue().splitlines()], err.getvalue()


@pytest.mark.parametrize("reply_format", ["bx", "tx"])
def test_prints_one_json_line_per_frame(reply_format: str) -> None:
    with AuroraEmulator(lambda: POSE, QUICK) as emulator:
        code, lines, err = _run([emulator.port, "--frames", "4", "--format", reply_format])
    assert code == 0, err
    assert len(lines) == 4
    frames = [line["frame"] for line in lines]
    assert frames == sorted(set(frames))  # new frames only
    # The unit's first frame after TSTART is MISSING while the field settles (if polled in
    # time): printed as is, then only valid ones.
    statuses = [line["status"] for line in lines]
    settling = statuses.count("missing")
    assert settling <= 1 and statuses[settling:] == ["valid"] * (4 - settling)
    for line in lines[settling:]:
        assert line["handle"] == 0x0A
        assert len(line["quat_wxyz"]) == 4 and len(line["pos_mm"]) == 3  # type: ignore[arg-type]
        assert math.degrees(line["theta_rad"]) == pytest.approx(35.0, abs=1.0)  # type: ignore[arg-type]
        assert math.degrees(line["phi_rad"]) == pytest.approx(-70.0, abs=2.0)  # type: ignore[arg-type]


def test_missing_sensor_prints_nulls() -> None:
    with AuroraEmulator(lambda: None, QUICK) as emulator:
        code, lines, _ = _run([emulator.port, "--frames", "1"])
    assert code == 0
    (line,) = lines
    assert line["status"] == "missing"
    assert line["quat_wxyz"] is None and line["theta_rad"] is None and line["phi_rad"] is None
    assert isinstance(line["frame"], int)


def test_register_takes_the_first_frame_as_straight() -> None:
    with AuroraEmulator(lambda: POSE, QUICK) as emulator:
        code, lines, _ = _run([emulator.port, "--frames", "3", "--register"])
    assert code == 0
    # The pose does not move, so relative to itself it stays within the noise of straight.
    assert all(math.degrees(line["theta_rad"]) < 1.5 for line in lines)  # type: ignore[arg-type]


def test_a_missing_port_is_an_error_in_words(tmp_path: Path) -> None:
    code, lines, err = _run([str(tmp_path / "ttyUSB7"), "--frames", "1"])
    assert code == 1 and not lines
    assert "cannot open" in err and "Traceback" not in err


def test_a_port_with_no_tracker_behind_it_times_out_in_words() -> None:
    master, slave = os.openpty()  # a port with nothing behind it
    tty.setraw(slave)
    try:
        code, _, err = _run([os.ttyname(slave), "--frames", "1", "--reset-timeout", "0.3"])
    finally:
        os.close(master)
        os.close(slave)
    assert code == 1
    assert "resetting the tracker, up to 0.3 s" in err  # the wait was announced ...
    assert "no RESET within 0.3 s" in err and "Traceback" not in err  # ... and its end


def test_frames_must_not_be_negative(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as caught:
        _parse(["/dev/null", "--frames", "-1"])
    assert caught.value.code == 2
    assert "must be 0 or more" in capsys.readouterr().err


def test_progress_while_a_reset_is_waited_out_and_a_skipped_tool_go_to_stderr() -> None:
    config = AuroraEmulatorConfig(time_scale=0.05, unprogrammed_tool=True)
    with AuroraEmulator(lambda: POSE, config) as emulator:
        with serial.Serial(emulator.port, 9600, timeout=1.0) as other_client:
            other_client.write(encode_command("COMM", "10000"))  # leaves the unit at 14400
            assert other_client.read_until(b"\r") == b"OKAYA896\r"
        code, lines, err = _run([emulator.port, "--frames", "2"])
        assert emulator.device.counters.resets == 1
    assert code == 0, err
    assert len(lines) == 4  # two frames, two handles: the sensor and the refused tool
    assert "labd probe-tracker: resetting the tracker, up to 12 s\n" in err
    assert "port handle 0B left out: tracker replied ERROR13 to PINIT:0B" in err
