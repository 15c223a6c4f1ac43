"""The emulated bench with the firmware's host build as its board (``[emulator] board =
"firmware"``): labd's driver -> the C firmware -> the regulators -> the simulated plant."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import pytest
from boards import HOST_BUILD, REPOSITORY, build_host_firmware, make_board

from labd.emulators import Bench, BenchProcess, FirmwareBoard
from labd.hardware import RegulatorCalibration
from labd.hardware.board import BoardDriver
from labd.profiles import Profile, load_profile


@pytest.fixture
def firmware_profile(tmp_path: Path) -> Profile:
    build_host_firmware()
    text = (REPOSITORY / "hardware_profiles" / "emulated.toml").read_text()
    assert 'board = "python"' in text
    path = tmp_path / "emulated_firmware.toml"
    path.write_text(text.replace('board = "python"', 'board = "firmware"'))
    return load_profile(path)


async def test_the_firmware_pressurises_the_plant_and_vents_it(firmware_profile: Profile) -> None:
    bench = Bench.from_profile(firmware_profile)
    assert isinstance(bench.board, FirmwareBoard)
    with bench:
        driver = await BoardDriver.open(bench.ports.board, watchdog_timeout_s=0.2)
        try:
            await driver.clear_faults()
            loop = asyncio.get_running_loop()
            until = loop.time() + 0.4
            while loop.time() < until:  # the control rate: each set-point feeds the watchdog
                driver.send_voltages([1.6, 0.1, 0.1])
                await asyncio.sleep(0.025)
            state = bench.state
            assert state.pressures_bar[0] > 1.0  # 0.1 V offset, 1 bar/V: heading to 1.5 bar
            assert abs(state.theta) > 0.05 and state.theta * state.u > 0  # bent by (1)
        finally:
            await driver.close(vent=True)
        assert bench.board.firmware.millivolts == (0, 0, 0)
        assert bench.board.regulators.steady_pressures_bar().tolist() == [0.0, 0.0, 0.0]


async def test_the_daemons_bench_process_runs_the_host_build(firmware_profile: Profile) -> None:
    bench = BenchProcess(firmware_profile)
    ports = await bench.start()
    try:
        assert bench._process is not None
        pid = bench._process.pid
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        programs = {os.path.realpath(f"/proc/{child}/exe") for child in children}
        assert str(HOST_BUILD.resolve()) in programs
        driver = await BoardDriver.open(ports.board, watchdog_timeout_s=0.2)
        try:
            await driver.clear_faults()
            ack = await driver.set_voltages([1.0, 0.5, 0.0])
            assert ack.millivolts == (1000, 500, 0)
        finally:
            await driver.close()
    finally:
        await bench.stop()


async def test_the_lpc1768_binary_pressurises_the_plant_and_vents_it(tmp_path: Path) -> None:
    # The bench with the flashed binary on the emulated chip as its board: the pins' volts
    # drive the regulators, their pressures the plant and the chip's ADC.
    profile = load_profile("emulated")
    assert profile.regulators is not None and profile.emulator is not None
    bench = Bench.from_profile(profile)
    bench.board = make_board("lpc1768",
                             calibration=RegulatorCalibration.from_profile(profile.regulators),
                             regulator_lag_s=profile.emulator.regulator_lag_s)
    with bench:
        driver = await BoardDriver.open(bench.ports.board, watchdog_timeout_s=0.2,
                                        ack_timeout_s=0.2)
        try:
            await driver.clear_faults()
            loop = asyncio.get_running_loop()
            until = loop.time() + 0.6
            while loop.time() < until:  # the control rate: each set-point feeds the watchdog
                driver.send_voltages([1.6, 0.1, 0.1])
                await asyncio.sleep(0.025)
            state = bench.state
            assert state.pressures_bar[0] > 1.0
            assert abs(state.theta) > 0.05 and state.theta * state.u > 0
            status = await driver.heartbeat()
            assert status.monitor_millivolts[0] > 300  # the chip's ADC sees chamber 0's monitor
        finally:
            await driver.close(vent=True)
        assert bench.board.firmware.millivolts == (0, 0, 0)
        assert bench.board.regulators.steady_pressures_bar().tolist() == [0.0, 0.0, 0.0]
