"""The flashed binary (firmware/build/lpc1768/labd-board.bin) on the emulated LPC1768
(tests/support/lpc1768.py): the LPC1768 layer's behaviour that the host build cannot show,
and the model's data-sheet checks. Every board here fails its test on a data-sheet violation
(``ArmBoard.stop``)."""

from __future__ import annotations

import os
import select
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
from armboard import ArmBoard
from boards import build_lpc1768_firmware
from lpc1768 import Lpc1768

from labd.hardware.board import (
    BoardDriver,
    BoardState,
    ClearFaults,
    Fault,
    FaultReport,
    FrameSplitter,
    SetVoltages,
    encode,
)


@pytest.fixture
def arm() -> Iterator[ArmBoard]:
    with ArmBoard(build=build_lpc1768_firmware(), regulator_lag_s=0.02) as board:
        yield board


@pytest.fixture
async def driver(arm: ArmBoard) -> AsyncIterator[BoardDriver]:
    board = await BoardDriver.open(arm.port, watchdog_timeout_s=0.2, ack_timeout_s=0.2)
    await board.clear_faults()
    yield board
    await board.close()


async def test_the_binary_boots_at_96_mhz_and_drives_the_pins(arm: ArmBoard,
                                                              driver: BoardDriver) -> None:
    chip = arm.chip()
    assert chip["cclk_hz"] == 96e6 and abs(chip["baud"] / 115200 - 1) < 0.005
    ack = await driver.set_voltages([1.2, 2.0, 0.5])
    assert ack.state is BoardState.ACTIVE and ack.millivolts == (1200, 2000, 500)
    volts = arm.chip()["volts"]
    assert volts == pytest.approx([1.2, 2.0, 0.5], abs=0.005)  # DAC, PWM1.6, PWM1.5
    assert arm.firmware.millivolts == (1200, 2000, 500)
    await driver.vent()
    assert arm.chip()["volts"] == [0.0, 0.0, 0.0]
    assert arm.chip()["violations"] == []


def test_the_output_pins_leave_their_pull_ups_first_thing_after_reset(arm: ArmBoard) -> None:
    # Before the C run-time and the clocks: within the first slice of instructions, at the
    # 4 MHz internal oscillator.
    assert arm.chip()["pulled_down_after_instructions"] == 0


async def test_the_watchdog_vents_a_silent_host_on_time(arm: ArmBoard,
                                                        driver: BoardDriver) -> None:
    driver.send_voltages([1.0, 1.0, 1.0])
    report = await driver.next_fault(1.0)
    assert report.new_faults is Fault.WATCHDOG
    # The chip vents within 1 ms of the deadline; the emulator takes its interrupts between
    # slices of instructions, a few milliseconds apart on a loaded machine.
    assert 200 <= report.since_last_command_ms <= 215
    assert arm.chip()["volts"] == [0.0, 0.0, 0.0]


async def test_a_stopped_pwm_is_an_internal_fault(arm: ArmBoard, driver: BoardDriver) -> None:
    await driver.set_voltages([0.5, 1.5, 1.5])
    arm.stop_pwm()  # PWM1.5/1.6 freeze high: the regulators see 3.3 V
    assert arm.chip()["volts"][1:] == [3.3, 3.3]
    driver.send_voltages([0.5, 1.0, 1.0])
    report = await driver.next_fault(1.0)
    assert report.new_faults & Fault.INTERNAL
    assert arm.chip()["volts"] == [0.0, 0.0, 0.0]  # the pins taken off it, GPIO low


async def test_a_stopped_systick_resets_the_chip_through_the_hardware_watchdog(
    arm: ArmBoard, driver: BoardDriver
) -> None:
    # With SysTick stopped the protocol watchdog is dead: only the WDT can still vent.
    driver.send_voltages([1.0, 1.0, 1.0])
    arm.stop_systick()
    report = await driver.next_fault(2.0)
    assert report.new_faults & Fault.POWER_ON and report.new_faults & Fault.INTERNAL
    chip = arm.chip()
    assert chip["resets"] == ["power-on", "watchdog"]
    assert chip["volts"] == [0.0, 0.0, 0.0]


async def test_the_monitors_ride_over_a_spiking_adc(arm: ArmBoard, driver: BoardDriver) -> None:
    arm.spike(1)  # every third conversion of AD0.1 reads full scale
    for _ in range(15):
        status = await driver.heartbeat()
        assert status.monitor_millivolts[1] < 100, status


def chip() -> Lpc1768:
    image = (build_lpc1768_firmware() / "labd-board.bin").read_bytes()
    return Lpc1768(image, -1, lambda: (0, 0, 0), (0, 0))


def test_the_model_flags_a_broken_pll_feed() -> None:
    lpc = chip()
    lpc._write_register(0x400FC08C, 0x55)
    assert "PLL0FEED: not 0xAA then 0x55" in lpc.violations


def test_the_model_flags_an_fcco_out_of_range_and_too_few_flash_wait_states() -> None:
    lpc = chip()
    lpc._write_register(0x400FC1A0, 0x20)  # main oscillator on
    lpc._write_register(0x400FC10C, 1)
    lpc._write_register(0x400FC084, 5 - 1)  # M = 5: FCCO 120 MHz
    lpc._write_register(0x400FC080, 1)
    lpc._write_register(0x400FC08C, 0xAA)
    lpc._write_register(0x400FC08C, 0x55)
    assert any("FCCO 120 MHz" in v for v in lpc.violations)
    lpc = chip()
    lpc.clksrcsel = 1
    lpc.pll.update(con_active=3, cfg_active=11)  # 288 MHz from the 12 MHz crystal
    lpc._write_register(0x400FC104, 2)  # 96 MHz with the reset's 4 flash clocks
    assert any(v.startswith("FLASHCFG: 4 flash clocks at CCLK 96.0 MHz") for v in lpc.violations)


def test_the_model_flags_uart_divisor_error_adc_clock_power_and_wdt_feed() -> None:
    lpc = chip()
    lpc.clksrcsel = 1
    lpc.pll.update(con_active=3, cfg_active=11)
    lpc.cclkcfg, lpc.pclksel[0] = 2, 1 << 6  # 96 MHz, UART0 at CCLK
    lpc._write_register(0x4000C00C, 0x83)
    lpc._write_register(0x4000C000, 50)  # 120 kbaud: +4.2 %
    lpc._write_register(0x4000C00C, 0x03)
    assert any("UART0: 120000 baud" in v for v in lpc.violations)
    lpc._write_register(0x40034000, (1 << 21))  # ADC unpowered, and CLKDIV 0: 24 MHz
    assert any(v.startswith("ADC used while unpowered") for v in lpc.violations)
    assert any(v.startswith("ADC clock 24.0 MHz") for v in lpc.violations)
    lpc._write_register(0x40000000, 3)
    lpc._write_register(0x40000008, 0xAA)
    lpc._write_register(0x40000004, 1000)
    assert "WDT register written between the two feed writes" in lpc.violations


async def test_a_short_frame_is_taken_without_waiting_for_the_character_time_out(
    arm: ArmBoard, driver: BoardDriver
) -> None:
    # A SET_VOLTAGES frame is 11 bytes: with the RX FIFO interrupting at 8 its tail waits for
    # the time-out (about 4 character times) and feeds the watchdog that much late.
    for _ in range(10):
        await driver.set_voltages([0.5, 0.5, 0.5])
    assert arm.chip()["character_timeouts"] == 0


def read_frames(fd: int, timeout_s: float) -> list[object]:
    splitter = FrameSplitter()
    frames: list[object] = []
    deadline = time.monotonic() + timeout_s
    while not frames:
        readable, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not readable:
            break
        frames += splitter.feed(os.read(fd, 4096))
    return frames


def test_the_board_reports_its_boot_and_a_watchdog_trip_unasked(tmp_path: Path) -> None:
    # The transmitter is started by hand: a FAULT report goes out although the host sends
    # nothing (no received byte wakes the UART interrupt that would otherwise start it).
    with ArmBoard(build=build_lpc1768_firmware()) as board:
        fd = os.open(board.port, os.O_RDWR | os.O_NOCTTY)
        try:
            frames = read_frames(fd, 2.0)
            assert frames and isinstance(frames[0], FaultReport), frames
            assert frames[0].new_faults & Fault.POWER_ON
            os.write(fd, encode(ClearFaults(1)) + encode(SetVoltages(2, (500, 0, 0))))
            replies = read_frames(fd, 2.0)
            assert replies, "no ACK"
            frames = []
            while not any(isinstance(f, FaultReport) for f in frames):
                more = read_frames(fd, 2.0)
                assert more, "no FAULT report after the watchdog tripped"
                frames += more
            report = next(f for f in frames if isinstance(f, FaultReport))
            assert report.new_faults is Fault.WATCHDOG
        finally:
            os.close(fd)


def test_the_model_flags_what_the_boot_rom_would_refuse() -> None:
    image = bytearray((build_lpc1768_firmware() / "labd-board.bin").read_bytes())
    image[0x1C] ^= 1  # the checksum no longer makes the vectors sum to 0
    image[0x2FC:0x300] = (0x43218765).to_bytes(4, "little")  # CRP3: SWD and ISP locked out
    lpc = Lpc1768(bytes(image), -1, lambda: (0, 0, 0), (0, 0))
    assert any(v.startswith("boot ROM: the first eight vectors") for v in lpc.violations)
    assert "boot ROM: code read protection 0x43218765 at 0x2FC" in lpc.violations
