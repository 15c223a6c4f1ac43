"""The steps of ``labd bringup`` (``labd/cli/_bringup.py`` registers the command).

Imported only when the command runs: it loads the drivers, the emulators and numpy.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from labd.core import ConfigError
from labd.emulators import BenchProcess
from labd.hardware import (
    AuroraDriver,
    AuroraError,
    AuroraSettings,
    RegulatorCalibration,
    TransportError,
    open_transport,
)
from labd.hardware.board import BoardDriver, BoardError, BoardState, Fault
from labd.model import CHAMBER_DIRECTIONS, BaseFrame, bending_angles, register_base_frame
from labd.profiles import Profile, load_profile

_NAME = "bringup"
CONFIRMATION_WORD = "pressurise"
#: Vented monitors read at most this [bar] (a monitor's offset, an ADC's noise).
MONITOR_ZERO_BAR = 0.05
#: A pulse must turn the tip at least this far [rad] (about 1 degree) ...
MIN_BEND_RAD = math.radians(1.0)
#: ... within this angle of the chamber's direction.
DIRECTION_TOLERANCE_RAD = math.radians(45.0)
_REFRESH_S = 0.04  # set-points during a pulse: faster than any watchdog labd configures


@dataclass
class Step:
    """One step's outcome: ``status`` is ``"pass"``, ``"fail"`` or ``"skip"``."""

    name: str
    status: str
    summary: str
    next_step: str = ""
    data: dict[str, Any] = field(default_factory=dict)


class Bringup:
    """Runs the steps against a profile's devices, printing each line to ``out``."""

    def __init__(self, profile: Profile, *, pressure_bar: float, pulse_s: float,
                 out: TextIO, confirmed: bool) -> None:
        self.profile = profile
        self.pressure_bar = pressure_bar
        self.pulse_s = pulse_s
        self.out = out
        self.confirmed = confirmed
        self.steps: list[Step] = []
        self.tracker: AuroraDriver | None = None
        self.board: BoardDriver | None = None
        self.base: BaseFrame | None = None
        self._handle: int | None = None
        assert profile.regulators is not None
        self.calibration = RegulatorCalibration.from_profile(profile.regulators)
        self.monitor_bar_per_v = [c.monitor_bar_per_v for c in profile.regulators.channels]

    # -- output --------------------------------------------------------------------------------

    def progress(self, text: str) -> None:
        """A line of progress during a long step."""
        print(f"       ... {text}", file=self.out, flush=True)

    def _announce(self, activity: str | None) -> None:
        if activity is not None:
            self.progress(activity)

    def record(self, step: Step) -> Step:
        """Keep ``step`` and print its line."""
        self.steps.append(step)
        mark = {"pass": "PASS", "fail": "FAIL", "skip": "SKIP"}[step.status]
        line = f"[{mark}] {step.name}: {step.summary}"
        if step.status != "pass" and step.next_step:
            line += f" -> next: {step.next_step}"
        print(line, file=self.out, flush=True)
        return step

    # -- the steps -----------------------------------------------------------------------------

    async def run(self, tracker_url: str, board_url: str) -> None:
        """Every step in order; a step that cannot run for want of an earlier one is skipped."""
        if await self.find_tracker(tracker_url):
            await self.see_sensors()
        if await self.find_board(board_url):
            await self.check_monitors_vented()
            if not self.confirmed:
                why = ("not confirmed: pressurising needs --yes or the word "
                       f"'{CONFIRMATION_WORD}' typed at the prompt")
                for index in range(3):
                    self.record(Step(f"chamber {index}", "skip", why, "rerun with --yes"))
                self.record(Step("watchdog", "skip", why, "rerun with --yes"))
                return
            if self.base is None:
                for index in range(3):
                    self.record(Step(f"chamber {index}", "skip", "no registered tracker frame",
                                     "fix the tracker steps above first"))
            else:
                await self.pulse_chambers()
            await self.time_watchdog()

    async def find_tracker(self, url: str) -> bool:
        """Step 1: open the tracker, find its speed, set it up and start tracking."""
        assert self.profile.tracker is not None
        try:
            settings = AuroraSettings.from_profile(self.profile.tracker, self.profile.source,
                                                   reconnect=False)
            transport = await open_transport(url)
        except (ConfigError, TransportError) as exc:
            self.record(Step("tracker", "fail", str(exc),
                             "check [tracker] url and that the tracker's USB cable is in"))
            return False
        self.tracker = AuroraDriver(transport, settings, on_activity=self._announce)
        started = time.monotonic()
        try:
            await self.tracker.start()
        except AuroraError as exc:
            self.record(Step("tracker", "fail", str(exc),
                             "is the tracker on (its lamp steady), the port right, the "
                             "user in the dialout group?"))
            return False
        link = self.tracker.link()
        data = {"url": url, "firmware": self.tracker.firmware, "start_up_s":
                time.monotonic() - started, **link, "breaks": self.tracker.stats.breaks}
        summary = (f"{link['speed_baud']} baud, firmware {self.tracker.firmware}, "
                   f"latency: {link['latency'] or 'not asked'}")
        if link["refused_speeds_baud"]:
            summary += f"; refused {link['refused_speeds_baud']}"
        self.record(Step("tracker", "pass", summary, data=data))
        return True

    async def see_sensors(self) -> None:
        """Step 2: the sensors enabled, those left out, a valid frame in the volume."""
        tracker = self.tracker
        assert tracker is not None
        skipped = {f"{h:02X}": why for h, why in tracker.skipped_handles.items()}
        data: dict[str, Any] = {"handles": [f"{h:02X}" for h in tracker.handles],
                                "skipped": skipped}
        self.progress("waiting for a valid frame inside the volume (the robot straight)")
        try:
            _, block = await tracker.first_valid_sample(10.0)
        except AuroraError as exc:
            self.record(Step("sensors", "fail", str(exc),
                             "put the sensor's tip inside the field generator's volume",
                             data=data))
            return
        assert block.quat_wxyz is not None
        self._handle = block.handle
        self.base = register_base_frame(block.quat_wxyz, origin_mm=block.pos_mm or (0, 0, 0))
        data.update(registered_handle=f"{block.handle:02X}", pos_mm=list(block.pos_mm or ()))
        summary = (f"handles {', '.join(data['handles'])} enabled, handle "
                   f"{block.handle:02X} in volume at {_mm(block.pos_mm)}")
        if skipped:
            summary += f"; left out: {skipped}"
            self.record(Step("sensors", "fail", summary,
                             "a sensor without SROM needs its .rom file in [[tracker."
                             "tool_definitions]]", data=data))
            return
        self.record(Step("sensors", "pass", summary, data=data))

    async def find_board(self, url: str) -> bool:
        """Step 3: the board answers; its protocol version and latched reset reason."""
        board_profile = self.profile.board
        assert board_profile is not None
        try:
            transport = await open_transport(url, baudrate=board_profile.baud)
        except TransportError as exc:
            self.record(Step("board", "fail", str(exc), "check [board] url and the USB cable"))
            return False
        board = BoardDriver(transport, ack_timeout_s=board_profile.ack_timeout_s,
                            missed_acks_fault=board_profile.missed_acks_fault,
                            heartbeat_period_s=board_profile.heartbeat_period_s,
                            watchdog_timeout_s=board_profile.watchdog_timeout_s)
        try:
            status = await board.start()
        except BoardError as exc:
            await board.close(vent=False)
            self.record(Step("board", "fail", str(exc),
                             "is the mbed flashed with labd's firmware (docs: flashing)?"))
            return False
        self.board = board
        reasons = [str(f.name).lower() for f in Fault if f and f & status.faults] or ["none"]
        data = {"url": url, "protocol_version": status.protocol_version,
                "reset_reason": reasons, "uptime_s": status.uptime_ms / 1000,
                "watchdog_timeout_ms": status.watchdog_timeout_ms}
        self.record(Step("board", "pass",
                         f"protocol {status.protocol_version}, reset reason "
                         f"{'+'.join(reasons)}, up {status.uptime_ms / 1000:.1f} s, watchdog "
                         f"{status.watchdog_timeout_ms} ms", data=data))
        return True

    async def check_monitors_vented(self) -> None:
        """Step 4: with the chambers vented the monitors read about 0 bar."""
        board = self.board
        assert board is not None
        await board.vent()
        status = await board.heartbeat()
        bars = self._monitor_bar(status.monitor_millivolts)
        wired = [b for b in bars if not math.isnan(b)]
        data = {"monitor_bar": _jsonable(bars)}
        if not wired:
            self.record(Step("monitors", "skip", "no monitor wired ([regulators] "
                             "monitor_bar_per_v)", "wire the regulators' monitors", data=data))
        elif max(abs(b) for b in wired) > MONITOR_ZERO_BAR:
            self.record(Step("monitors", "fail", f"vented but reading {_bars(bars)}",
                             "check the regulators' supply and the monitor wiring "
                             "(offset or a swapped pin)", data=data))
        else:
            self.record(Step("monitors", "pass", f"vented: {_bars(bars)}", data=data))

    async def pulse_chambers(self) -> None:
        """Step 5: each chamber alone at a low pressure; its pressure and the tip's answer."""
        expected = [self._expected_direction(i) for i in range(3)]
        measured: list[np.ndarray | None] = []
        for index in range(3):
            measured.append(await self._pulse(index, expected))
        self._diagnose_sign(expected, measured)

    async def time_watchdog(self) -> None:
        """Step 6: outputs left alone while pressurised: the board must vent in time."""
        board = self.board
        assert board is not None and self.profile.board is not None
        limit_s = self.profile.board.watchdog_timeout_s
        volts = self._volts_for(0)
        try:
            await board.clear_faults()
            board.send_voltages(volts)
            sent = time.monotonic()
            status = await board.heartbeat()  # answered after the set-point: is it ACTIVE?
        except BoardError as exc:
            self.record(Step("watchdog", "fail", f"could not pressurise: {exc}",
                             "clear the board's faults (reset it) and rerun"))
            return
        if status.state is not BoardState.ACTIVE:
            self.record(Step("watchdog", "fail", f"the board is {status.state.name.lower()}, "
                             "not pressurised", "clear the board's faults (reset it) and rerun"))
            return
        self.progress(f"set-points stopped; the board should vent within {limit_s * 1e3:.0f} ms")
        try:
            report = await board.next_fault(max(1.0, 5 * limit_s))
        except BoardError as exc:
            await board.vent()
            self.record(Step("watchdog", "fail", f"no vent: {exc}",
                             "do not run closed loops: reflash the firmware"))
            return
        host_s = time.monotonic() - sent
        board_s = report.since_last_command_ms / 1000
        data = {"watchdog_timeout_s": limit_s, "board_since_last_command_s": board_s,
                "host_measured_s": host_s, "faults": int(report.new_faults)}
        ok = bool(report.new_faults & Fault.WATCHDOG) and board_s <= 1.5 * limit_s + 0.02
        summary = (f"vented {board_s * 1e3:.0f} ms after the last set-point (board clock; "
                   f"host {host_s * 1e3:.0f} ms), timeout {limit_s * 1e3:.0f} ms")
        self.record(Step("watchdog", "pass" if ok else "fail", summary,
                         "the firmware's watchdog is late: do not run closed loops", data=data))
        with contextlib.suppress(BoardError):
            await board.clear_faults()

    # -- pulses ----------------------------------------------------------------------------------

    def _expected_direction(self, chamber: int) -> np.ndarray:
        """Unit bending direction of ``chamber`` alone, in the base frame, by (1).

        An emulated bench's plant is planar: only the part along its plane can show.
        """
        direction = np.asarray(CHAMBER_DIRECTIONS[chamber], dtype=np.float64)
        emulator = self.profile.emulator
        if self.profile.tier == "emulated" and emulator is not None:
            plane = np.array([math.cos(emulator.bending_plane_rad),
                              math.sin(emulator.bending_plane_rad)])
            direction = float(np.sign(direction @ plane)) * plane
        return direction / np.linalg.norm(direction)

    def _volts_for(self, output: int) -> tuple[float, float, float]:
        pressures = np.zeros(3)
        pressures[output] = self.pressure_bar
        a, b, c = (float(v) for v in self.calibration.volts(pressures))
        return a, b, c

    async def _pulse(self, output: int, expected: list[np.ndarray]) -> np.ndarray | None:
        board, tracker = self.board, self.tracker
        assert board is not None and tracker is not None and self.base is not None
        name = f"chamber {output}"
        self.progress(f"{name} at {self.pressure_bar:.2f} bar for {self.pulse_s:g} s")
        try:
            before = await self._bending()
            await board.clear_faults()
            deadline = time.monotonic() + self.pulse_s
            while time.monotonic() < deadline:
                # Not awaited: a late ACK is no failure, the next set-point supersedes it.
                board.send_voltages(self._volts_for(output))
                await asyncio.sleep(_REFRESH_S)
            after = await self._bending()
            status = await board.heartbeat()  # still pressurised: the monitors at the end
        except (BoardError, AuroraError) as exc:
            self.record(Step(name, "fail", str(exc), "check the board and tracker steps"))
            return None
        finally:
            with contextlib.suppress(BoardError):
                await board.vent()
        measured_bar = self._monitor_bar(status.monitor_millivolts)[output]
        vector = None if after is None or before is None else after - before
        data: dict[str, Any] = {"output": output, "commanded_bar": self.pressure_bar,
                                "measured_bar": _jsonable([measured_bar])[0],
                                "expected_direction": expected[output].tolist()}
        problems: list[tuple[str, str]] = []
        tolerance = self.profile.regulators.pressure_tolerance_bar  # type: ignore[union-attr]
        if not math.isnan(measured_bar) and abs(measured_bar - self.pressure_bar) > tolerance:
            problems.append((f"monitor reads {measured_bar:.2f} bar",
                             f"output {output}'s regulator: supply, tube or monitor wiring"))
        if vector is None:
            problems.append(("no valid tracker frame", "keep the sensor in the volume"))
        else:
            bend = float(np.linalg.norm(vector))
            data.update(bend_rad=bend, bend_vector=vector.tolist())
            if bend < MIN_BEND_RAD:
                problems.append((f"the tip turned only {math.degrees(bend):.2f} deg",
                                 "is the chamber's tube connected and unkinked?"))
            else:
                angle = _angle(vector, expected[output])
                data["direction_error_rad"] = angle
                if angle > DIRECTION_TOLERANCE_RAD:
                    like = [j for j in range(3) if _angle(vector, expected[j])
                            <= DIRECTION_TOLERANCE_RAD]
                    as_of = (f"as chamber {' or '.join(map(str, like))} should" if like
                             else "as no chamber should")
                    problems.append((f"the tip bent {math.degrees(angle):.0f} deg off its "
                                     f"direction, {as_of}",
                                     f"output {output} feeds the wrong chamber (swap the "
                                     "tubes) or the registration is off"))
        pressure = ("" if math.isnan(measured_bar) else f"monitor {measured_bar:.2f} bar, ")
        if problems:
            what, fix = zip(*problems, strict=True)
            self.record(Step(name, "fail", pressure + "; ".join(what), "; ".join(fix), data))
        else:
            assert vector is not None
            self.record(Step(name, "pass", f"{pressure}tip bent "
                             f"{math.degrees(float(np.linalg.norm(vector))):.1f} deg towards "
                             f"{math.degrees(math.atan2(vector[1], vector[0])):.0f} deg, "
                             f"{math.degrees(data['direction_error_rad']):.0f} deg off", data=data))
        await self._settle()
        return vector

    def _diagnose_sign(self, expected: list[np.ndarray],
                       measured: list[np.ndarray | None]) -> None:
        """All three opposite their directions: a sign, not a tube (say so once)."""
        if any(m is None or np.linalg.norm(m) < MIN_BEND_RAD for m in measured):
            return
        opposite = all(_angle(m, -e) <= DIRECTION_TOLERANCE_RAD  # type: ignore[arg-type]
                       for m, e in zip(measured, expected, strict=True))
        if opposite:
            self.record(Step("bending sign", "fail",
                             "every chamber bends the tip opposite its direction",
                             "the registration's x-axis is reversed (the robot's chamber 0 "
                             "faces the other way in the tracker's frame) or the pressure sign "
                             "in the model is swapped: fix the mounting or the profile"))

    async def _bending(self) -> np.ndarray | None:
        """The tip's bending vector ``theta (cos phi, sin phi)`` now, about the base [rad]."""
        tracker = self.tracker
        assert tracker is not None and self.base is not None
        _, block = await tracker.first_valid_sample(2.0, self._handle)
        assert block.quat_wxyz is not None
        theta, phi = bending_angles(block.quat_wxyz, self.base)
        return np.array([theta * math.cos(phi), theta * math.sin(phi)])

    async def _settle(self) -> None:
        """Wait, vented, for the tip to come back to rest (at most ten pulse lengths)."""
        deadline = time.monotonic() + 10 * self.pulse_s
        while time.monotonic() < deadline:
            bend = await self._bending()
            if bend is not None and float(np.linalg.norm(bend)) < MIN_BEND_RAD:
                return
            await asyncio.sleep(0.05)

    def _monitor_bar(self, millivolts: tuple[int, int, int] | None) -> list[float]:
        if millivolts is None:
            return [math.nan] * 3
        return [math.nan if k is None else k * mv / 1000
                for k, mv in zip(self.monitor_bar_per_v, millivolts, strict=True)]

    async def close(self) -> None:
        """Vent and close both devices."""
        if self.board is not None:
            with contextlib.suppress(Exception):
                await self.board.close(vent=True)
        if self.tracker is not None:
            with contextlib.suppress(Exception):
                await self.tracker.stop()


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    cosine = float(a @ b) / (float(np.linalg.norm(a)) * float(np.linalg.norm(b)))
    return math.acos(max(-1.0, min(1.0, cosine)))


def _mm(pos: tuple[float, float, float] | None) -> str:
    return "?" if pos is None else "(" + ", ".join(f"{x:.0f}" for x in pos) + ") mm"


def _bars(bars: list[float]) -> str:
    return ", ".join("-" if math.isnan(b) else f"{b:.2f}" for b in bars) + " bar"


def _jsonable(values: list[float]) -> list[float | None]:
    return [None if math.isnan(v) else v for v in values]


# -- the command ---------------------------------------------------------------------------------


def run(args: argparse.Namespace, out: TextIO | None = None,
        ask: Callable[[str], str] | None = None) -> int:
    """The sub-command; returns its exit status."""
    out = out or sys.stdout
    try:
        profile = load_profile(args.profile)
    except ConfigError as exc:
        print(f"labd {_NAME}: {exc}", file=sys.stderr)
        return 2
    if profile.tier == "sim" or profile.tracker is None or profile.board is None:
        print(f"labd {_NAME}: profile {profile.name!r} has no tracker and board to bring up "
              "(use an emulated or bench profile)", file=sys.stderr)
        return 2
    limit = min(profile.actuation.max_pressure_bar)
    if not (0 < args.pressure_bar <= limit) or not 0.1 <= args.pulse_s <= 5.0:
        print(f"labd {_NAME}: --pressure must be in (0, {limit}] bar (the profile's limit) and "
              "--pulse in [0.1, 5] s", file=sys.stderr)
        return 2
    confirmed = args.yes or profile.tier == "emulated"
    if not confirmed and (ask is not None or sys.stdin.isatty()):
        question = (f"This pulses each chamber of {profile.name!r} at {args.pressure_bar} bar. "
                    f"Type '{CONFIRMATION_WORD}' to go on: ")
        confirmed = (ask or input)(question).strip().lower() == CONFIRMATION_WORD
    bringup = Bringup(profile, pressure_bar=args.pressure_bar, pulse_s=args.pulse_s, out=out,
                      confirmed=confirmed)
    report_path = args.report or Path(f"bringup-{profile.name}.json")
    try:
        asyncio.run(_run(bringup))
    except RuntimeError as exc:  # the emulated bench did not start
        print(f"labd {_NAME}: {exc}", file=sys.stderr)
        return 1
    report = {"profile": profile.name, "source": profile.source, "tier": profile.tier,
              "pressure_bar": args.pressure_bar, "pulse_s": args.pulse_s,
              "confirmed": confirmed, "passed": all(s.status == "pass" for s in bringup.steps),
              "steps": [asdict(step) for step in bringup.steps]}
    report_path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"report: {report_path}", file=out)
    return 0 if report["passed"] else 1


async def _run(bringup: Bringup) -> None:
    profile = bringup.profile
    assert profile.tracker is not None and profile.board is not None
    tracker_url, board_url = profile.tracker.url, profile.board.url
    bench: BenchProcess | None = None
    if profile.tier == "emulated" and (tracker_url is None or board_url is None):
        bringup.progress("starting the emulated bench")
        bench = BenchProcess(profile)
        ports = await bench.start()
        tracker_url, board_url = ports.tracker, ports.board
    assert tracker_url is not None and board_url is not None
    try:
        await bringup.run(tracker_url, board_url)
    finally:
        await bringup.close()
        if bench is not None:
            await bench.stop()
