"""``labd probe-board PORT [--volts a,b,c] [--seconds S]``: drive the board, print its status.

labd's own board driver connects (docs/board-protocol.md section 7), sets the watchdog,
clears the board's latched faults, commands the volts at the control rate and prints one JSON
object per STATUS report::

    {"t": 0.1, "state": "ACTIVE", "faults": [], "volts": [1.0, 2.0, 0.0],
     "monitor_volts": [0.9, 1.9, 0.0], "watchdog_timeout_ms": 200, "uptime_ms": 5230,
     "bad_frames": 0, "protocol_version": 2, "ack_latency_ms": 0.4}

``volts`` are the outputs as the board reports them applied; ``monitor_volts`` what its ADC
reads from the regulators' pressure monitors (protocol 2). Without ``--volts`` the board
stays vented and only heartbeats go out. At the end (or on Ctrl-C) the board is vented. A
fault report from the board is printed as ``{"event": "fault", ...}`` and ends the probe with
exit code 1, as do board and port errors; bad arguments exit with 2 (argparse).

Works on the real board (``/dev/ttyACM0``), the firmware's host build and the emulator.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any, TextIO

from labd.cli._probe_common import add_probe_parser, non_negative_float, positive_float

if TYPE_CHECKING:
    from labd.hardware.board import Fault, FaultReport, Status

_SUBCOMMAND = "probe-board"


def register(subparsers: Any) -> None:
    """Add ``probe-board`` to the ``labd`` sub-command parsers."""
    parser = add_probe_parser(
        subparsers, _SUBCOMMAND,
        "drive the mbed regulator board and print its status reports as JSON lines", __doc__,
        "serial port: /dev/ttyACM0, a pty, or a pyserial URL")
    parser.add_argument("--volts", type=_three_volts, default=None, metavar="A,B,C",
                        help="output voltages [V], each 0..3.3 (default: stay vented)")
    parser.add_argument("--seconds", type=non_negative_float, default=2.0, metavar="S",
                        help="how long to run (default 2; 0: until interrupted)")
    parser.add_argument("--watchdog", type=float, default=0.2, metavar="S",
                        help="watchdog timeout to configure [s] (default 0.2)")
    parser.add_argument("--rate", type=positive_float, default=40.0, metavar="HZ",
                        help="set-points per second (default 40, the control rate)")
    parser.add_argument("--status-period", type=positive_float, default=0.1, metavar="S",
                        help="ask for a STATUS report this often [s] (default 0.1)")
    parser.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run the probe; returns the exit code (0 ok, 1 board fault, board or port error)."""
    import asyncio

    from labd.hardware import TransportError
    from labd.hardware.board import BoardError

    out = out or sys.stdout
    err = err or sys.stderr
    if 2 / args.rate > args.watchdog:
        print(f"labd {_SUBCOMMAND}: --watchdog {args.watchdog} s must cover two set-point "
              f"periods (--rate {args.rate} Hz)", file=err)
        return 2
    try:
        return asyncio.run(probe(args.url, volts_v=args.volts, seconds=args.seconds,
                                 watchdog_s=args.watchdog, rate_hz=args.rate,
                                 status_period_s=args.status_period, baud=args.baud, out=out))
    except (BoardError, TransportError, ValueError) as exc:
        print(f"labd {_SUBCOMMAND}: {args.url}: {exc}", file=err)
        return 1


async def probe(url: str, *, volts_v: tuple[float, float, float] | None, seconds: float,
                watchdog_s: float, rate_hz: float, status_period_s: float, baud: int,
                out: TextIO) -> int:
    """Connect, run for ``seconds`` (0: forever), vent; returns the exit code."""
    import asyncio

    from labd.hardware import open_transport
    from labd.hardware.board import BoardDriver

    transport = await open_transport(url, baudrate=baud)
    driver = BoardDriver(transport, watchdog_timeout_s=watchdog_s)
    loop = asyncio.get_running_loop()
    try:
        await driver.start()
        await driver.clear_faults()
        started = loop.time()
        next_tick = next_status = started
        while seconds == 0 or loop.time() - started < seconds:
            if not driver.faults.empty():
                report = driver.faults.get_nowait()
                _emit(out, fault_record(report, loop.time() - started))
                return 1
            now = loop.time()
            if volts_v is not None and now >= next_tick:
                driver.send_voltages(volts_v)
                next_tick += 1 / rate_hz
            if now >= next_status:
                status = await driver.heartbeat()
                _emit(out, status_record(status, loop.time() - started,
                                         driver.link.last_ack_latency_s))
                next_status += status_period_s
            wake = min(next_status, next_tick if volts_v is not None else next_status)
            await asyncio.sleep(max(0.0, wake - loop.time()))
        return 0
    finally:
        await driver.close(vent=True)


def status_record(status: Status, t: float, latency_s: float | None) -> dict[str, Any]:
    """Build the JSON object of one STATUS report."""
    from labd.hardware.board import volts

    return {
        "t": round(t, 4),
        "state": status.state.name,
        "faults": _fault_names(status.faults),
        "volts": [volts(mv) for mv in status.millivolts],
        "monitor_volts": [volts(mv) for mv in status.monitor_millivolts],
        "watchdog_timeout_ms": status.watchdog_timeout_ms,
        "uptime_ms": status.uptime_ms,
        "bad_frames": status.bad_frames,
        "protocol_version": status.protocol_version,
        "ack_latency_ms": None if latency_s is None else round(latency_s * 1000, 3),
    }


def fault_record(report: FaultReport, t: float) -> dict[str, Any]:
    """Build the JSON object of an unsolicited FAULT report."""
    return {
        "event": "fault",
        "t": round(t, 4),
        "new_faults": _fault_names(report.new_faults),
        "faults": _fault_names(report.faults),
        "state": report.state.name,
        "since_last_command_ms": report.since_last_command_ms,
    }


def _fault_names(faults: Fault) -> list[str]:
    from labd.hardware.board import Fault

    return [f.name for f in Fault if f and f in faults and f.name is not None]


def _emit(out: TextIO, record: dict[str, Any]) -> None:
    out.write(json.dumps(record) + "\n")
    out.flush()


def _three_volts(text: str) -> tuple[float, float, float]:
    from labd.hardware.board import FULL_SCALE_MV

    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"three numbers a,b,c expected, got {text!r}") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"three voltages a,b,c expected, got {len(values)}")
    for v in values:
        if not 0.0 <= v <= FULL_SCALE_MV / 1000:
            raise argparse.ArgumentTypeError(f"{v} V is outside 0..{FULL_SCALE_MV / 1000} V")
    return values[0], values[1], values[2]
