"""Sessions in a row against an emulator as unkind as the unit.

The emulator hears the host only at its own line speed, keeps its speed and mode between
sessions, takes its real time for INIT, PINIT, TSTART and resets (here at a twentieth,
``time_scale``; the driver's timeouts are scaled alike), and resets on a serial break, which
reaches it through the transport's break listeners (a pty carries none). One test runs at
real timing. Everything goes through the kernel's pty driver; nothing is patched.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import serial

from labd.core import ConfigError
from labd.emulators import AuroraEmulator, AuroraEmulatorConfig, sensor_pose_from_bending
from labd.hardware import (
    AuroraDriver,
    AuroraProtocolError,
    AuroraSettings,
    AuroraSetupError,
    AuroraTimeout,
    DriverState,
    HandleStatus,
    PortStatus,
    open_transport,
)
from labd.hardware.aurora import decode_reply, encode_command, encode_reply
from labd.profiles import ToolDefinitionProfile, TrackerProfile

REPOSITORY = Path(__file__).resolve().parents[2]
POSE = sensor_pose_from_bending(math.radians(20.0), math.radians(30.0), (0.0, 0.0, -200.0))
SCALE = 0.05
UNIT = AuroraEmulatorConfig(time_scale=SCALE)  # PINIT 0.1 s, TSTART 0.05 s, reset 0.15 s
# The driver's defaults scaled like the unit's latencies (reset 12 s -> 0.6 s, INIT 5 s ->
# 0.25 s); the speed probe keeps a short real timeout, as the unit echoes at once.
DRIVER = AuroraSettings(
    reply_timeout_s=0.25,
    probe_timeout_s=0.1,
    init_timeout_s=5.0 * SCALE,
    setup_timeout_s=6.0 * SCALE,
    reset_timeout_s=12.0 * SCALE,
    reconnect_delay_s=(0.02, 0.1),
)


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[AuroraEmulator]:
    with AuroraEmulator(lambda: POSE, UNIT, link_path=tmp_path / "aurora") as emulator:
        yield emulator


async def _session(port: str, settings: AuroraSettings = DRIVER) -> AuroraDriver:
    """Start a driver, wait for a usable frame, stop it; returns the stopped driver."""
    driver = AuroraDriver(await open_transport(port), settings)
    async with driver:
        _, block = await driver.first_valid_sample(2.0)
        assert block.status is HandleStatus.VALID
    return driver


def _leave_unit_at(port: str, comm: str) -> None:
    """Another client: opens at 9600, sends COMM and goes away.

    ``10000`` (14400) leaves the unit at a speed labd does not probe.
    """
    with serial.Serial(port, 9600, timeout=1.0) as client:
        client.write(encode_command("COMM", comm))
        reply = decode_reply(client.read_until(b"\r"))
        if reply == "RESET":
            # A reset that ended while no client had the port open: a pseudo-terminal keeps
            # what the unit sent then (a real serial port would have dropped it).
            reply = decode_reply(client.read_until(b"\r"))
        assert reply == "OKAY"


# -- finding 1: stop() left the unit at 115200, so every later start needed a break --------------


async def test_three_sessions_in_a_row_need_no_reset(emulator: AuroraEmulator) -> None:
    for session in range(3):
        driver = await _session(emulator.port)
        assert driver.stats.breaks == 0, session
        assert emulator.device.baud == 9600  # COMM 00000 on stop: the next one starts at 9600
        assert not emulator.device.tracking
    assert emulator.device.counters.resets == 0  # never a break: no beeps, no SROMs re-read
    assert emulator.device.counters.commands["COMM"] == 6  # up to 115200, back to 9600, x3


_TRACK_UNTIL_KILLED = """
import asyncio, sys
from labd.hardware import AuroraDriver, open_transport
async def main():
    async with AuroraDriver(await open_transport(sys.argv[1])) as driver:
        await driver.first_valid_sample(10)
        print("tracking", flush=True)
        await asyncio.Event().wait()
asyncio.run(main())
"""


def test_a_session_killed_mid_tracking_leaves_a_unit_the_next_one_finds(
    emulator: AuroraEmulator,
) -> None:
    with subprocess.Popen(
        [sys.executable, "-c", _TRACK_UNTIL_KILLED, emulator.port],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, cwd=REPOSITORY,
    ) as killed:
        try:
            assert killed.stdout is not None
            assert killed.stdout.readline() == b"tracking\n"
        finally:
            killed.send_signal(signal.SIGKILL)
            killed.wait(10)
    assert emulator.device.tracking and emulator.device.baud == 115200
    driver = asyncio.run(_session(emulator.port))
    assert driver.stats.breaks == 0 and emulator.device.counters.resets == 0


async def test_a_unit_another_client_left_at_14400_is_reset_once(
    emulator: AuroraEmulator,
) -> None:
    _leave_unit_at(emulator.port, "10000")
    assert emulator.device.baud == 14400  # a speed the driver does not probe
    activities: list[str | None] = []
    driver = AuroraDriver(await open_transport(emulator.port), DRIVER,
                          on_activity=activities.append)
    async with driver:
        await driver.first_valid_sample(2.0)
    assert driver.stats.breaks == 1 and emulator.device.counters.resets == 1
    assert "resetting the tracker, up to 0.6 s" in activities
    assert activities[-1] is None  # and the message is gone once the reset is over


async def test_a_unit_another_client_left_at_57600_is_found_without_a_reset(
    emulator: AuroraEmulator,
) -> None:
    _leave_unit_at(emulator.port, "40000")
    assert emulator.device.baud == 57600  # neither 115200 nor 9600 hears it now
    async with AuroraDriver(await open_transport(emulator.port), DRIVER) as driver:
        await driver.first_valid_sample(2.0)
        assert driver.link_speed == 115200
    assert driver.stats.breaks == 0 and emulator.device.counters.resets == 0


_SKSURGERY_SESSION = """
import sys
from sksurgerynditracker.nditracker import NDITracker
tracker = NDITracker({"tracker type": "aurora", "serial port": sys.argv[1]})
tracker.start_tracking()
tracker.get_frame()
tracker.stop_tracking()
tracker.close()
"""


def _sksurgery_session(port: str) -> None:
    done = subprocess.run([sys.executable, "-c", _SKSURGERY_SESSION, port],
                          capture_output=True, text=True, timeout=30, check=False)
    assert done.returncode == 0, done.stderr


def test_start_after_scikit_surgerynditracker_left_the_unit_at_115200(
    emulator: AuroraEmulator,
) -> None:
    _sksurgery_session(emulator.port)
    assert emulator.device.baud == 115200  # its close() sends no COMM
    driver = asyncio.run(_session(emulator.port))
    assert driver.stats.breaks == 0
    # And back: ndicapi probes at 9600 and its break cannot reach an emulator in this process,
    # so it only finds the unit because labd's stop() left it at 9600.
    _sksurgery_session(emulator.port)
    assert emulator.device.counters.resets == 0


# -- finding 3: RESET capped at 3 s; a break before the last reset ended --------------------------


async def test_a_six_second_reset_is_waited_out_with_a_single_break(tmp_path: Path) -> None:
    config = replace(UNIT, reset_s=6.0)  # 0.3 s here; the old 3 s cap scales to 0.15 s
    with AuroraEmulator(lambda: POSE, config) as emulator:
        _leave_unit_at(emulator.port, "10000")
        old_cap = replace(DRIVER, reset_timeout_s=3.0 * SCALE, reconnect=False)
        with pytest.raises(AuroraTimeout, match=r"no RESET within 0\.15 s"):
            await _session(emulator.port, old_cap)
        async with asyncio.timeout(2.0):
            while emulator.device.resetting:
                await asyncio.sleep(0.01)
        _leave_unit_at(emulator.port, "10000")
        # The default, 12 s, waits it out.
        driver = await _session(emulator.port)
        assert driver.stats.breaks == 1 and emulator.device.counters.resets == 2


async def test_reconnection_waits_out_a_six_second_reset_instead_of_breaking_again(
    tmp_path: Path,
) -> None:
    config = replace(UNIT, reset_s=6.0)
    with AuroraEmulator(lambda: POSE, config) as emulator:
        async with AuroraDriver(await open_transport(emulator.port),
                                replace(DRIVER, max_consecutive_failures=3)) as driver:
            await driver.first_valid_sample(2.0)
            emulator.device.responsive = False  # hangs: only a break brings it back
            await driver.wait_for_state(DriverState.RECONNECTING, timeout_s=2.0)
            await driver.wait_for_state(DriverState.STREAMING, timeout_s=5.0)
            await driver.first_valid_sample(2.0)
            assert driver.stats.breaks == 1 and emulator.device.counters.resets == 1
            assert driver.stats.reconnects == 1


async def test_stale_bytes_before_the_break_and_before_reset_do_not_fail_start_up(
    tmp_path: Path,
) -> None:
    config = replace(UNIT, reset_noise=b"\x00")  # a break often leaves a NUL in the UART
    with AuroraEmulator(lambda: POSE, config) as emulator:
        _leave_unit_at(emulator.port, "10000")
        transport = await open_transport(emulator.port)
        emulator.device.inject_output(b"\xf8")  # stale garbage from before
        driver = AuroraDriver(transport, DRIVER)
        async with driver:
            await driver.first_valid_sample(2.0)
        assert driver.stats.breaks == 1


async def test_silence_is_reset_once_and_reported_in_words() -> None:
    master, slave = os.openpty()  # nothing behind the port: it never answers
    try:
        driver = AuroraDriver(await open_transport(os.ttyname(slave)), DRIVER)
        with pytest.raises(AuroraTimeout, match="switched on and its cable plugged in"):
            await driver.start()
        assert driver.stats.breaks == 1
        await driver.stop()
    finally:
        os.close(master)
        os.close(slave)


# -- at real timing: INIT longer than the old 0.5 s, a reset longer than ndicapi's probe ----------


async def test_real_timing_a_slow_init_after_a_two_second_reset() -> None:
    config = AuroraEmulatorConfig(init_s=1.0, pinit_s=0.2, tstart_s=0.2, reset_s=2.0)
    with AuroraEmulator(lambda: POSE, config) as emulator:
        _leave_unit_at(emulator.port, "10000")
        activities: list[str | None] = []
        started = time.monotonic()
        driver = AuroraDriver(await open_transport(emulator.port), on_activity=activities.append)
        async with driver:  # the driver's defaults: reset 12 s, INIT 5 s
            elapsed = time.monotonic() - started
            await driver.first_valid_sample(2.0)
        assert elapsed > 3.0  # the reset and INIT took their time and were waited out
        assert "resetting the tracker, up to 12 s" in activities
        assert driver.stats.breaks == 1


# -- finding 2: INIT's answer must be OKAY ---------------------------------------------------------


async def test_a_late_reset_line_is_not_taken_for_inits_answer(
    emulator: AuroraEmulator,
) -> None:
    emulator.device.prefix_reply["INIT"] = encode_reply("RESET")  # RESET lands after INIT
    driver = await _session(emulator.port)
    assert driver.firmware == "AURORA Rev 011.000"  # VER got its own answer: still in step


async def test_init_answered_with_anything_but_okay_fails_start_up(
    emulator: AuroraEmulator,
) -> None:
    emulator.device.prefix_reply["INIT"] = encode_reply("D.001.007")  # a stale APIREV answer
    with pytest.raises(AuroraProtocolError, match=r"INIT: answered 'D\.001\.007', not OKAY"):
        await _session(emulator.port, replace(DRIVER, reconnect=False))


# -- finding 5: the handle flow after TSTOP; a second sensor without SROM -------------------------


async def test_a_second_tool_without_srom_is_left_out_and_named(tmp_path: Path) -> None:
    with AuroraEmulator(lambda: POSE, replace(UNIT, unprogrammed_tool=True)) as emulator:
        driver = AuroraDriver(await open_transport(emulator.port), DRIVER)
        async with driver:
            _, block = await driver.first_valid_sample(2.0)
            assert driver.handles == (0x0A,) and block.handle == 0x0A
            assert list(driver.skipped_handles) == [0x0B]
            assert "ERROR13" in driver.skipped_handles[0x0B]
            assert "unable to initialise the port handle" in driver.skipped_handles[0x0B]
            # ... and the message says what to do: name a .rom file for its port.
            assert "port 2 has no programmed SROM" in driver.skipped_handles[0x0B]
            assert "tool_definitions" in driver.skipped_handles[0x0B]


# 752 bytes, the size of an NDI .rom file: not a multiple of PVWR's 64, so the last is padded.
ROM = (b"NDI\x00" + bytes(range(256)) * 3)[:752]


async def test_a_tool_without_srom_is_initialised_from_the_rom_file_named_for_its_port(
    tmp_path: Path,
) -> None:
    (tmp_path / "roms").mkdir()
    (tmp_path / "roms" / "sensor.rom").write_bytes(ROM)
    definition = ToolDefinitionProfile(port=2, rom="roms/sensor.rom")
    tracker = TrackerProfile(tool_definitions=(definition,))
    from_profile = AuroraSettings.from_profile(tracker, tmp_path / "bench.toml")
    settings = replace(DRIVER, tool_definitions=from_profile.tool_definitions)
    with AuroraEmulator(lambda: POSE, replace(UNIT, unprogrammed_tool=True)) as emulator:
        async with AuroraDriver(await open_transport(emulator.port), settings) as driver:
            sample, _ = await driver.first_valid_sample(2.0)
            assert driver.handles == (0x0A, 0x0B)
            assert driver.skipped_handles == {} and driver.defined_handles == {0x0B: 2}
            assert [h.handle for h in sample.handles] == [0x0A, 0x0B]
            assert emulator.device.tool_definition(2) == ROM + bytes(768 - 752)
            assert emulator.device.tool_definition(1) == b""  # the programmed sensor: untouched
            assert emulator.device.counters.commands["PVWR"] == 12


def test_an_unreadable_rom_file_is_a_config_error_naming_its_key(tmp_path: Path) -> None:
    tracker = TrackerProfile(tool_definitions=(ToolDefinitionProfile(port=2, rom="none.rom"),))
    with pytest.raises(ConfigError, match=r"tracker\.tool_definitions\.0\.rom.*none\.rom"):
        AuroraSettings.from_profile(tracker, tmp_path / "bench.toml")
    (tmp_path / "big.rom").write_bytes(bytes(2048))
    tracker = TrackerProfile(tool_definitions=(ToolDefinitionProfile(port=2, rom="big.rom"),))
    with pytest.raises(ConfigError, match=r"1\.\.1024 bytes"):
        AuroraSettings.from_profile(tracker, tmp_path / "bench.toml")


async def test_a_failed_handle_flow_after_tstop_still_restarts_tracking(
    emulator: AuroraEmulator,
) -> None:
    async with AuroraDriver(await open_transport(emulator.port), DRIVER) as driver:
        await driver.first_valid_sample(2.0)
        emulator.device.sensor_plugged = False
        await _wait_for(driver, lambda s: s.handles[0].status is HandleStatus.DISABLED)
        # A tool without SROM goes in: the handle flow ends with no sensor enabled.
        emulator.device.sensor_srom_programmed = False
        emulator.device.sensor_plugged = True
        async with asyncio.timeout(3.0):
            while emulator.device.counters.commands["TSTART"] < 2:
                await _polls(driver, 1)
        errors = driver.stats.device_errors
        await _polls(driver, 10)  # the unit tracks again: BX answered, no ERROR0C
        assert emulator.device.tracking
        assert driver.stats.device_errors == errors and driver.state is DriverState.STREAMING
        assert 0x0A in driver.skipped_handles


async def _polls(driver: AuroraDriver, count: int) -> None:
    """Wait until the driver has polled ``count`` more times (each poll is a round trip)."""
    target = driver.stats.polls + count
    async with asyncio.timeout(3.0):
        while driver.stats.polls < target:
            with contextlib.suppress(AuroraTimeout):  # DISABLED-only: only changes publish
                await driver.next_sample(0.05)


async def _wait_for(driver: AuroraDriver, accept: object, timeout_s: float = 2.0) -> None:
    assert callable(accept)
    async with asyncio.timeout(timeout_s):
        while not accept(await driver.next_sample()):
            pass


# -- finding 4: the first VALID, in-volume frame ---------------------------------------------------


async def test_missing_and_out_of_volume_first_frames_are_waited_past(tmp_path: Path) -> None:
    config = replace(UNIT, first_frames_missing=3, first_frames_out_of_volume=3)
    with AuroraEmulator(lambda: POSE, config) as emulator:
        async with AuroraDriver(await open_transport(emulator.port), DRIVER) as driver:
            seen = [await driver.next_sample(1.0)]
            sample, block = await driver.first_valid_sample(2.0)
            assert seen[0].handles[0].status is HandleStatus.MISSING
            assert block.status is HandleStatus.VALID and block.port_status is not None
            assert not block.port_status & PortStatus.OUT_OF_VOLUME
            assert sample.frame is not None and seen[0].frame is not None
            assert sample.frame - seen[0].frame >= 8 * 3  # past the settling frames


async def test_a_sensor_never_in_volume_times_out_in_words(tmp_path: Path) -> None:
    far = replace(POSE, pos_mm=(0.0, 0.0, -900.0))
    with AuroraEmulator(lambda: far, UNIT) as emulator:
        async with AuroraDriver(await open_transport(emulator.port), DRIVER) as driver:
            with pytest.raises(AuroraTimeout, match="valid but out of volume"):
                await driver.first_valid_sample(0.3)


# -- finding 6: WARNING replies, BX drained after a bad start -------------------------------------


async def test_warnings_are_logged_and_tracking_goes_on(
    emulator: AuroraEmulator, caplog: pytest.LogCaptureFixture
) -> None:
    emulator.device.warn_on["PENA"] = 0x02
    with caplog.at_level(logging.WARNING, logger="labd.aurora"):
        driver = await _session(emulator.port)
    assert driver.warnings == [("PENA:0AD", "WARNING02")]
    assert "WARNING02 to PENA:0AD" in caplog.text


async def test_after_a_garbled_bx_start_the_rest_is_drained(emulator: AuroraEmulator) -> None:
    async with AuroraDriver(await open_transport(emulator.port), DRIVER) as driver:
        await driver.first_valid_sample(2.0)
        before = driver.stats
        emulator.device.garble_bx_starts(1, rest_after_s=0.01)
        async with asyncio.timeout(2.0):
            while driver.stats.polls < before.polls + 10:
                await driver.next_sample()
        # One bad reply, and only one: its tail did not spoil the next.
        assert driver.stats.protocol_errors - before.protocol_errors == 1
        assert driver.stats.crc_errors == before.crc_errors
        assert driver.stats.timeouts == before.timeouts


async def test_no_sensor_at_all_is_a_setup_error_and_the_unit_is_left_at_9600(
    emulator: AuroraEmulator,
) -> None:
    emulator.device.sensor_plugged = False
    with pytest.raises(AuroraSetupError, match="plugged in"):
        await _session(emulator.port)
    assert emulator.device.baud == 9600
