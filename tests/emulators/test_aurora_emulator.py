"""The Aurora emulator: the device side of the Combined API, without I/O and over a real pty.

Replies are checked against the spec's literal byte strings where it gives them; the last
tests point an independent NDI client (scikit-surgerynditracker, in its own process because
ndicapy holds the GIL while it waits on the port) at the emulator's pty.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import termios
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial

from labd.emulators import (
    AuroraDevice,
    AuroraEmulator,
    AuroraEmulatorConfig,
    SensorPose,
    sensor_pose_from_bending,
)
from labd.hardware.aurora import (
    HandleStatus,
    PortStatus,
    SystemStatus,
    TrackingReply,
    decode_bx_reply,
    decode_reply,
    decode_tx_reply,
    encode_command,
    encode_error_reply,
)
from labd.model import BaseFrame, bending_angles, coil_axis, quat_to_matrix

POSE = sensor_pose_from_bending(math.radians(30), math.radians(45), (10.5, -20.25, -150.0))
# The interpreter's tests: no latencies and no settling frames, so each reply comes at once.
INSTANT = AuroraEmulatorConfig(time_scale=0.0, first_frames_missing=0)
QUIET = replace(INSTANT, pos_noise_mm=0.0, angle_noise_deg=0.0)
# Over a pty: the real latencies at a twentieth.
QUICK = AuroraEmulatorConfig(time_scale=0.05)


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def advance_frames(self, frames: int) -> None:
        self.now += 0.025 * frames


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture(autouse=True)
def _no_leaked_threads() -> Iterator[None]:
    before = {t for t in threading.enumerate() if t.name.startswith("labd-")}
    yield
    leaked = {t for t in threading.enumerate() if t.name.startswith("labd-")} - before
    assert not leaked, f"threads left running: {leaked}"


def _ask(device: AuroraDevice, wire: bytes) -> bytes:
    return device.receive(wire)


def _set_up(device: AuroraDevice) -> None:
    for wire in [b"INIT:E3A5\r", b"PINIT:0a0DEA\r", b"PENA:0aD6D07\r", b"TSTART:5423\r"]:
        if wire.startswith(b"PINIT"):
            _ask(device, b"PHSR:02E17E\r")
        assert _ask(device, wire) == b"OKAYA896\r", wire


def _bx(device: AuroraDevice, option: str = "0801") -> TrackingReply:
    return decode_bx_reply(_ask(device, encode_command("BX", option)))


# -- the command interpreter, without I/O ------------------------------------------------------


def test_handle_flow_answers_with_the_spec_bytes(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    # The order scikit-surgerynditracker sends them in (spec section 12).
    assert _ask(device, b"INIT:E3A5\r") == b"OKAYA896\r"
    assert _ask(device, b"GETINFO:Features.Firmware.Version0492\r") == b"ERROR016BC2\r"
    assert _ask(device, b"VER:065EE\r").startswith(b"Aurora Control Firmware\n")
    assert _ask(device, b"COMM:500000048\r") == b"OKAYA896\r"
    assert device.baud_code == "5"
    assert _ask(device, b"PHSR:02E17E\r") == b"010A001C1B5\r"  # the Guide's PHSR example
    assert _ask(device, b"PINIT:0a0DEA\r") == b"OKAYA896\r"
    assert _ask(device, b"PHSR:02E17E\r") == b"001414\r"  # "no tools"
    assert _ask(device, b"PINIT:0a0DEA\r") == b"OKAYA896\r"  # again: still OKAY
    assert decode_reply(_ask(device, b"PHSR:0321BF\r")) == "010A011"
    assert _ask(device, b"PENA:0aD6D07\r") == b"OKAYA896\r"
    assert decode_reply(_ask(device, encode_command("PHSR", "04"))) == "010A031"
    assert _ask(device, b"TSTART:5423\r") == b"OKAYA896\r"
    assert device.tracking
    assert _ask(device, b"TSTOP:2C14\r") == b"OKAYA896\r"
    assert not device.tracking


def test_space_format_and_case_are_accepted(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    assert _ask(device, b"INIT \r") == b"OKAYA896\r"
    assert _ask(device, b"apirev \r") == b"D.001.0075194\r"
    assert _ask(device, b"BEEP 1\r") == b"1D4C1\r"
    assert _ask(device, b"ECHO Testing!\r") == b"Testing!A81C\r"
    assert _ask(device, b"GET Info.Timeout.PINIT\r") == b"Info.Timeout.PINIT=5\n96A7\r"


def test_bad_crc_unknown_commands_and_wrong_mode_get_the_devices_errors(
    clock: FakeClock,
) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    assert _ask(device, b"INIT:E3A6\r") == b"ERROR046802\r"
    assert device.counters.crc_errors == 1
    assert _ask(device, encode_command("FROB", "12")) == b"ERROR016BC2\r"
    assert _ask(device, b"garbage\r") == b"ERROR016BC2\r"
    _set_up(device)
    assert _ask(device, b"PHSR:02E17E\r") == b"ERROR0C4E42\r"  # setup-only, while tracking
    _ask(device, b"TSTOP:2C14\r")
    assert _ask(device, b"BX:080100EC\r") == b"ERROR0C4E42\r"  # tracking-only, in setup


def test_commands_split_across_reads_and_several_in_one(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    assert _ask(device, b"IN") == b""
    assert _ask(device, b"IT:E3A5\rAPIREV:443E\r") == b"OKAYA896\rD.001.0075194\r"


def test_pena_before_pinit_and_unknown_handles(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    _ask(device, b"INIT:E3A5\r")
    _ask(device, b"PHSR:02E17E\r")
    assert _ask(device, encode_command("PENA", "0AD")) == encode_error_reply(0x0E)
    assert _ask(device, encode_command("PINIT", "0B")) == encode_error_reply(0x2B)
    assert _ask(device, encode_command("PINIT", "zz")) == encode_error_reply(0x08)


def test_bx_frame_carries_the_given_pose_exactly_without_noise(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, QUIET, clock=clock)
    _set_up(device)
    (block,) = _bx(device).handles
    assert block.status is HandleStatus.VALID
    assert block.port_status == PortStatus(0x31)
    assert block.indicator == 0.0
    assert block.pos_mm == pytest.approx(POSE.pos_mm, abs=1e-4)
    assert block.quat_wxyz == pytest.approx((0.96593, -0.18301, 0.18301, 0.0), abs=1e-5)


def test_frame_counter_advances_8_per_25_ms_and_repeats_within_a_frame(
    clock: FakeClock,
) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    _set_up(device)
    first = _bx(device).handles[0]
    again = _bx(device).handles[0]
    assert again == first  # polled within one frame: the same frame, the same noisy pose
    clock.advance_frames(1)
    second = _bx(device).handles[0]
    assert second.frame == (first.frame or 0) + 8
    assert second.pos_mm != first.pos_mm  # a new measurement, new noise
    clock.advance_frames(40)
    assert _bx(device).handles[0].frame == (first.frame or 0) + 8 * 41


def test_tstart_80_resets_the_frame_counter(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    _set_up(device)
    clock.advance_frames(10)
    assert _bx(device).handles[0].frame == 80
    _ask(device, b"TSTOP:2C14\r")
    assert _ask(device, b"TSTART:801B0B\r") == b"OKAYA896\r"
    assert _bx(device).handles[0].frame == 0


def test_noise_has_the_specified_rms_and_is_reproducible(clock: FakeClock) -> None:
    devices = [AuroraDevice(lambda: POSE, INSTANT, clock=clock) for _ in range(2)]
    for device in devices:
        _set_up(device)
    true_axis = coil_axis(POSE.quat_wxyz)
    pos_errors, angle_errors = [], []
    for _ in range(1000):
        clock.advance_frames(1)
        wires = [_ask(device, b"BX:080100EC\r") for device in devices]
        assert wires[0] == wires[1]  # same seed, same bytes
        (block,) = decode_bx_reply(wires[0]).handles
        assert block.pos_mm is not None and block.quat_wxyz is not None
        pos_errors.append(np.subtract(block.pos_mm, POSE.pos_mm))
        cos = float(np.clip(coil_axis(block.quat_wxyz) @ true_axis, -1.0, 1.0))
        angle_errors.append(math.degrees(math.acos(cos)))
    pos_rms = math.sqrt(np.mean(np.sum(np.square(pos_errors), axis=1)))
    angle_rms = math.sqrt(np.mean(np.square(angle_errors)))
    assert pos_rms == pytest.approx(0.7, rel=0.05)
    assert angle_rms == pytest.approx(0.2, rel=0.05)
    other = AuroraDevice(lambda: POSE, replace(INSTANT, seed=1), clock=clock)
    _set_up(other)
    assert _ask(other, b"BX:080100EC\r") != _ask(devices[0], b"BX:080100EC\r")


def test_missing_sensor_keeps_its_frame_number(clock: FakeClock) -> None:
    pose: list[SensorPose | None] = [POSE]
    device = AuroraDevice(lambda: pose[0], INSTANT, clock=clock)
    _set_up(device)
    pose[0] = None
    clock.advance_frames(1)
    (block,) = _bx(device).handles
    assert block.status is HandleStatus.MISSING
    assert block.port_status == PortStatus(0x31) and block.frame == 8
    pose[0] = POSE
    clock.advance_frames(1)
    assert _bx(device).handles[0].status is HandleStatus.VALID


def test_out_of_volume_is_reported_only_with_option_0800(clock: FakeClock) -> None:
    far = SensorPose(pos_mm=(0.0, 0.0, -900.0), quat_wxyz=POSE.quat_wxyz)
    device = AuroraDevice(lambda: far, INSTANT, clock=clock)
    _set_up(device)
    (block,) = _bx(device, "0001").handles
    assert block.status is HandleStatus.MISSING
    assert block.port_status == PortStatus(0x71)  # the spec's example: 0x71
    (block,) = _bx(device, "0801").handles
    assert block.status is HandleStatus.VALID
    assert block.port_status is not None and block.port_status & PortStatus.OUT_OF_VOLUME


def test_unplugged_sensor_reports_disabled_and_is_offered_for_freeing(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    _set_up(device)
    device.sensor_plugged = False
    reply = _bx(device)
    assert [h.status for h in reply.handles] == [HandleStatus.DISABLED]
    assert reply.system_status & SystemStatus.PORT_UNOCCUPIED
    assert not _bx(device).system_status  # an event is reported once
    tx = decode_tx_reply(decode_reply(_ask(device, b"TX:0801C19B\r")))
    assert tx.handles[0].status is HandleStatus.DISABLED
    _ask(device, b"TSTOP:2C14\r")
    assert decode_reply(_ask(device, b"PHSR:01E03E\r")) == "010A000"
    assert _ask(device, b"PHF:0aF30C\r") == b"OKAYA896\r"
    device.sensor_plugged = True
    assert decode_reply(_ask(device, b"PHSR:02E17E\r")) == "010A001"


def test_a_failing_pose_source_reads_as_missing(clock: FakeClock) -> None:
    def broken() -> SensorPose:
        raise RuntimeError("plant crashed")

    device = AuroraDevice(broken, INSTANT, clock=clock)
    _set_up(device)
    assert _bx(device).handles[0].status is HandleStatus.MISSING
    assert isinstance(device.last_pose_error, RuntimeError)


def test_tx_reply_matches_the_bx_reply(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    _set_up(device)
    bx = _bx(device)
    tx = decode_tx_reply(decode_reply(_ask(device, b"TX:0801C19B\r")))
    assert tx.handles[0].frame == bx.handles[0].frame
    assert tx.handles[0].quat_wxyz == pytest.approx(bx.handles[0].quat_wxyz, abs=1e-4)


def test_firmware_without_bx_refuses_it(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, replace(INSTANT, supports_bx=False), clock=clock)
    _set_up(device)
    assert _ask(device, b"BX:080100EC\r") == b"ERROR016BC2\r"


def test_corrupted_replies_fail_their_crc_on_the_host(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    device.corrupt_replies(1)
    damaged = _ask(device, b"INIT:E3A5\r")
    assert damaged != b"OKAYA896\r" and damaged.endswith(b"\r") and damaged.count(b"\r") == 1
    assert _ask(device, b"INIT:E3A5\r") == b"OKAYA896\r"


def test_sensor_pose_from_bending_round_trips_through_the_orientation_module() -> None:
    rng = np.random.default_rng(3)
    base = BaseFrame(quat_to_matrix(rng.normal(size=4)), origin_mm=[5.0, -7.0, -250.0])
    pose = sensor_pose_from_bending(1.1, -2.0, (1.0, 2.0, 30.0), base, roll_rad=0.9)
    assert bending_angles(pose.quat_wxyz, base) == pytest.approx((1.1, -2.0))
    expected = base.origin_mm + base.rotation_fb @ np.array([1.0, 2.0, 30.0])
    assert pose.pos_mm == pytest.approx(tuple(expected))


# -- over a real pseudo-terminal -----------------------------------------------------------------


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def _read_reply(fd: int) -> bytes:
    data = b""
    while not data.endswith(b"\r"):
        chunk = os.read(fd, 256)
        assert chunk, "the pty closed"
        data += chunk
    return data


def test_pty_is_raw_and_answers_a_client(tmp_path: Path) -> None:
    fds_before = _open_fds()
    with AuroraEmulator(lambda: POSE, QUICK) as emulator:
        fd = os.open(emulator.port, os.O_RDWR | os.O_NOCTTY)
        try:
            attrs = termios.tcgetattr(fd)
            assert not attrs[3] & (termios.ECHO | termios.ICANON)  # raw, no echo
            os.write(fd, b"INIT:E3A5\r")
            assert _read_reply(fd) == b"OKAYA896\r"
        finally:
            os.close(fd)
        # The client closed its end; the device must still answer the next one (no EIO).
        fd = os.open(emulator.port, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"APIREV:443E\r")
            assert _read_reply(fd) == b"D.001.0075194\r"
        finally:
            os.close(fd)
    assert _open_fds() == fds_before


def test_unplug_and_replug_move_the_symlink(tmp_path: Path) -> None:
    link = tmp_path / "aurora"
    fds_before = _open_fds()
    with AuroraEmulator(lambda: POSE, QUICK, link_path=link) as emulator:
        assert emulator.port == str(link) and link.resolve() == Path(emulator.slave_name)
        fd = os.open(emulator.port, os.O_RDWR | os.O_NOCTTY)
        try:
            emulator.unplug()
            assert not link.exists() and not emulator.plugged
            with pytest.raises(OSError):
                os.write(fd, b"INIT:E3A5\r")
                os.read(fd, 16)
        finally:
            os.close(fd)
        emulator.replug()
        assert link.exists() and emulator.plugged
        fd = os.open(emulator.port, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"INIT:E3A5\r")
            assert _read_reply(fd) == b"OKAYA896\r"
        finally:
            os.close(fd)
    assert not link.exists()
    assert _open_fds() == fds_before


def test_stop_is_idempotent_and_a_second_start_is_refused() -> None:
    emulator = AuroraEmulator(lambda: POSE, QUICK)
    emulator.start()
    with pytest.raises(RuntimeError):
        emulator.start()
    emulator.stop()
    emulator.stop()


# -- an independent client: scikit-surgerynditracker (ndicapi) ----------------------------------

_SKSURGERY_CLIENT = """
import json, sys
from sksurgerynditracker.nditracker import NDITracker
tracker = NDITracker({"tracker type": "aurora", "serial port": sys.argv[1],
                      "use quaternions": True})
tracker.start_tracking()
wanted, valid_only = int(sys.argv[2]), sys.argv[3] == "valid"
printed = 0
for _ in range(wanted if not valid_only else 100 * wanted):
    handles, _, frames, tracking, _ = tracker.get_frame()
    values = [[float(v) for v in t.reshape(-1)] for t in tracking]
    if valid_only and values[0][0] != values[0][0]:  # NaN: MISSING while the field settles
        continue
    print(json.dumps({"handles": [int(h) for h in handles],
                      "frames": [int(f) for f in frames], "tracking": values}))
    printed += 1
    if printed == wanted:
        break
tracker.stop_tracking()
tracker.close()
"""


def _run_sksurgery(port: str, frames: int, *, valid_only: bool = False) -> list[dict[str, Any]]:
    """``frames`` frames read by scikit-surgerynditracker; with ``valid_only``, the first that
    carry a pose (however many polls fall in the settling after TSTART: the client polls as
    fast as the line allows, the field settles over the unit's frames)."""
    done = subprocess.run(
        [sys.executable, "-c", _SKSURGERY_CLIENT, port, str(frames),
         "valid" if valid_only else "all"],
        capture_output=True,
        text=True,
        timeout=20,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return [json.loads(line) for line in done.stdout.splitlines()]


@pytest.mark.parametrize(
    ("freeze_tag", "reply"), [("AURORA Rev 011", "BX"), ("AURORA Rev 008", "TX")]
)
def test_scikit_surgerynditracker_tracks_the_emulator(freeze_tag: str, reply: str) -> None:
    theta, phi = math.radians(40.0), math.radians(-110.0)
    base = BaseFrame(
        quat_to_matrix([math.cos(0.3), math.sin(0.3), 0.0, 0.0]), origin_mm=[0.0, 0.0, -250.0]
    )
    pose = sensor_pose_from_bending(theta, phi, (20.0, -30.0, 60.0), base, roll_rad=1.3)
    config = replace(QUICK, freeze_tag=freeze_tag, first_frames_missing=0)
    with AuroraEmulator(lambda: pose, config) as emulator:
        frames = _run_sksurgery(emulator.port, 5)
        counters = emulator.device.counters
    assert counters.commands[reply] == 5 and counters.crc_errors == 0
    for frame in frames:
        assert frame["handles"] == [0x0A]
        quat, pos = frame["tracking"][0][:4], frame["tracking"][0][4:]
        got_theta, got_phi = bending_angles(quat, base)
        # The emulator's noise: 0.2 degrees RMS on the axis; TX's 4 decimals add ~0.01 degrees.
        assert math.degrees(abs(got_theta - theta)) < 1.0
        assert math.degrees(abs(math.remainder(got_phi - phi, 2 * math.pi))) < 2.0
        assert np.linalg.norm(np.subtract(pos, pose.pos_mm)) < 3.5


def test_scikit_surgerynditracker_sees_a_missing_sensor_as_nan() -> None:
    with AuroraEmulator(lambda: None, QUICK) as emulator:
        (frame,) = _run_sksurgery(emulator.port, 1)
    assert all(math.isnan(v) for v in frame["tracking"][0])


# -- as unkind as the unit: speed, COMM, breaks, latencies, settling, SROM ----------------------


class LatencyClock(FakeClock):
    def advance(self, seconds: float) -> None:
        self.now += seconds


def test_the_unit_hears_only_its_own_speed_and_switches_after_comms_okay(
    clock: FakeClock,
) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    device.host_baud = 115200  # the host is faster than the unit's 9600
    reply = device.receive(b"\rINIT:E3A5\r")
    assert reply == b""  # noise to the unit: no CR reaches it, so no answer
    assert device.counters.garbled_in == 11
    device.host_baud = 9600
    assert device.receive(b"\r") == b"ERROR016BC2\r"  # the noise, now ended by a CR
    assert device.receive(b"COMM:500000048\r") == b"OKAYA896\r"  # still at 9600 ...
    assert device.baud == 115200  # ... then switched
    assert device.receive(b"INIT:E3A5\r") == b""  # the host still at 9600: noise again
    device.inject_output(b"RESETBE6F\r")
    garbage = device.poll()  # what the unit sends at 115200 reaches a 9600 host as noise
    assert len(garbage) == 10 and b"\r" not in garbage and device.counters.garbled_out == 10
    device.host_baud = 115200
    assert device.receive(b"\r") == b"ERROR016BC2\r"
    assert device.receive(b"INIT:E3A5\r") == b"OKAYA896\r"


def test_a_break_resets_the_unit_after_its_reset_time(clock: FakeClock) -> None:
    latency = LatencyClock()
    config = replace(INSTANT, time_scale=1.0, init_s=0.0, pinit_s=0.0, tstart_s=0.0)
    device = AuroraDevice(lambda: POSE, config, clock=clock, latency_clock=latency)
    _set_up(device)
    device.receive(b"COMM:500000048\r")
    clock.advance_frames(10)
    device.serial_break()
    assert device.resetting and not device.tracking and device.baud == 9600
    assert device.receive(b"INIT:E3A5\r") == b""  # deaf while it resets
    latency.advance(2.9)
    assert device.poll() == b""
    latency.advance(0.1)  # reset_s = 3 s
    assert device.poll() == b"RESETBE6F\r"
    assert device.resetting and device.counters.resets == 1  # settling
    assert device.receive(b"INIT:E3A5\r") == b""  # too soon after RESET: dropped
    assert device.counters.dropped_while_settling == len(b"INIT:E3A5\r")
    latency.advance(config.settle_after_reset_s)
    assert not device.resetting
    assert device.receive(b"INIT:E3A5\r") == b"OKAYA896\r"  # the INIT sent while deaf is lost
    assert decode_reply(device.receive(b"PHSR:0020FF\r")) == "010A001"  # handles re-read
    assert device.receive(b"PINIT:0a0DEA\r") == b"OKAYA896\r"


def test_pinit_takes_its_time_and_later_commands_wait_their_turn(clock: FakeClock) -> None:
    latency = LatencyClock()
    config = replace(INSTANT, time_scale=0.5)  # PINIT 2 s -> 1 s
    device = AuroraDevice(lambda: POSE, config, clock=clock, latency_clock=latency)
    device.receive(b"INIT:E3A5\r")
    latency.advance(1.0)
    assert device.poll() == b"OKAYA896\r"
    device.receive(b"PHSR:02E17E\r")
    assert device.receive(b"PINIT:0a0DEA\rAPIREV:443E\r") == b""  # reading the SROM
    assert device.next_due_s() == pytest.approx(latency.now + 1.0)
    latency.advance(0.99)
    assert device.poll() == b""
    latency.advance(0.01)
    assert device.poll() == b"OKAYA896\rD.001.0075194\r"  # then the command that waited


def test_the_first_frames_after_tstart_are_missing_then_out_of_volume(clock: FakeClock) -> None:
    config = replace(INSTANT, first_frames_missing=2, first_frames_out_of_volume=1)
    device = AuroraDevice(lambda: POSE, config, clock=clock)
    _set_up(device)
    statuses = []
    for _ in range(4):
        (block,) = _bx(device).handles
        out = bool(block.port_status is not None and block.port_status & PortStatus.OUT_OF_VOLUME)
        statuses.append((block.status, out))
        clock.advance_frames(1)
    assert statuses == [
        (HandleStatus.MISSING, False),
        (HandleStatus.MISSING, False),
        (HandleStatus.VALID, True),  # reported only because the host asked with 0800
        (HandleStatus.VALID, False),
    ]


def test_a_tool_without_srom_refuses_pinit_with_error13(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, replace(INSTANT, unprogrammed_tool=True), clock=clock)
    device.receive(b"INIT:E3A5\r")
    assert decode_reply(device.receive(b"PHSR:02E17E\r")) == "020A0010B001"
    assert device.receive(b"PINIT:0a0DEA\r") == b"OKAYA896\r"
    assert device.receive(encode_command("PINIT", "0B")) == encode_error_reply(0x13)
    assert decode_reply(device.receive(b"PHSR:02E17E\r")) == "010B001"  # still waiting


def test_soft_reset_answers_okay_at_9600(clock: FakeClock) -> None:
    device = AuroraDevice(lambda: POSE, INSTANT, clock=clock)
    device.receive(b"COMM:500000048\r")
    assert device.receive(encode_command("RESET", "0")) == b"OKAYA896\r"
    assert device.baud == 9600 and device.counters.resets == 0


def test_over_a_pty_the_host_speed_decides_and_the_unit_keeps_it_across_a_replug(
    tmp_path: Path,
) -> None:
    link = tmp_path / "aurora"
    with AuroraEmulator(lambda: POSE, QUICK, link_path=link) as emulator:
        with serial.Serial(emulator.port, 115200, timeout=0.3) as client:
            client.write(b"INIT:E3A5\r")
            assert client.read_until(b"\r") == b""  # a 9600 unit hears 115200 as noise
            client.baudrate = 9600
            client.write(b"\rCOMM:500000048\r")
            assert client.read_until(b"\r").endswith(b"ERROR016BC2\r")  # the noise ended
            assert client.read_until(b"\r") == b"OKAYA896\r"
            client.baudrate = 115200
            client.write(b"APIREV:443E\r")
            assert client.read_until(b"\r") == b"D.001.0075194\r"
        emulator.unplug()
        emulator.replug()
        with serial.Serial(emulator.port, 115200, timeout=0.3) as client:
            client.write(b"APIREV:443E\r")  # still at 115200 after the cable was out
            assert client.read_until(b"\r") == b"D.001.0075194\r"
        emulator.power_cycle()  # switched off and on: 9600 again, RESET after booting
        with serial.Serial(emulator.port, 9600, timeout=2.0) as client:
            assert client.read_until(b"\r") == b"RESETBE6F\r"
    assert emulator.device.counters.resets == 1
