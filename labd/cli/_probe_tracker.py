"""``labd probe-tracker URL [--frames N]``: connect to an NDI Aurora and print its frames.

One JSON object per line and per handle of every new frame::

    {"frame": 1000, "handle": 10, "status": "valid", "quat_wxyz": [...], "pos_mm": [...],
     "theta_rad": 0.52, "phi_rad": 0.79, "port_status": 49, "out_of_volume": false,
     "system_status": 0}

``quat_wxyz``, ``pos_mm``, ``theta_rad`` and ``phi_rad`` are null unless the handle is valid.
The angles are relative to the field generator's z-axis, or with ``--register`` to the
first valid, in-volume frame (the manipulator held straight). Slow steps of start-up are
announced on stderr ("resetting the tracker, up to 12 s"). Errors go to stderr in words; the
exit code is 1 for a tracker or port error, 2 for bad arguments (argparse).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any, TextIO

from labd.cli._probe_common import add_probe_parser, non_negative_int, positive_float

if TYPE_CHECKING:
    from labd.hardware import AuroraSettings, HandleTransform, TrackerSample
    from labd.model import BaseFrame

_SUBCOMMAND = "probe-tracker"


def register(subparsers: Any) -> None:
    """Add ``probe-tracker`` to the ``labd`` sub-command parsers."""
    parser = add_probe_parser(
        subparsers, _SUBCOMMAND, "connect to an NDI Aurora and print its frames as JSON lines",
        __doc__, "serial port: device path, pty, socket://host:port (pyserial URL)")
    parser.add_argument(
        "--frames",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="stop after N frames (default 0: until interrupted)",
    )
    parser.add_argument(
        "--baud",
        type=int,
        default=115200,
        choices=(9600, 19200, 38400, 57600, 115200, 230400),
        help="speed to switch to with COMM after INIT (default 115200)",
    )
    parser.add_argument(
        "--format",
        choices=("bx", "tx"),
        default="bx",
        dest="reply_format",
        help="tracking replies to ask for (default bx)",
    )
    parser.add_argument(
        "--register",
        action="store_true",
        help="take the first valid frame as the undeflected pose (the base frame)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="give up when no new frame arrives for S seconds (default 5)",
    )
    parser.add_argument(
        "--reset-timeout",
        type=positive_float,
        default=None,
        metavar="S",
        help="longest wait for the tracker to come back from a serial break "
        "(default: the Guide's worst case, AuroraSettings.reset_timeout_s)",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run the probe; returns the exit code (0 ok, 1 tracker or port error)."""
    import asyncio

    from labd.hardware import AuroraError, AuroraSettings, TransportError

    out = out or sys.stdout
    err = err or sys.stderr
    try:
        asyncio.run(
            probe(
                args.url,
                frames=args.frames,
                settings=AuroraSettings(
                    baudrate=args.baud,
                    reply_format=args.reply_format,
                    reset_timeout_s=(AuroraSettings.reset_timeout_s
                                     if args.reset_timeout is None else args.reset_timeout),
                ),
                register=args.register,
                timeout_s=args.timeout,
                out=out,
                err=err,
            )
        )
    except (AuroraError, TransportError) as exc:
        print(f"labd {_SUBCOMMAND}: {args.url}: {exc}", file=err)
        return 1
    return 0


async def probe(
    url: str,
    *,
    frames: int,
    settings: AuroraSettings,
    register: bool,
    timeout_s: float,
    out: TextIO,
    err: TextIO | None = None,
) -> None:
    """Connect, start tracking and write ``frames`` new frames (0: forever) to ``out``.

    Slow steps of start-up are announced on ``err`` as they begin.
    """
    from labd.hardware import AuroraDriver, open_transport
    from labd.model import register_base_frame

    def announce(activity: str | None) -> None:
        if activity is not None and err is not None:
            print(f"labd {_SUBCOMMAND}: {activity}", file=err, flush=True)

    transport = await open_transport(url)
    base: BaseFrame | None = None
    printed = 0
    async with AuroraDriver(transport, settings, on_activity=announce) as driver:
        for skipped, reason in driver.skipped_handles.items():
            announce(f"port handle {skipped:02X} left out: {reason}")
        if register:
            _, block = await driver.first_valid_sample(timeout_s)
            assert block.quat_wxyz is not None
            base = register_base_frame(block.quat_wxyz, origin_mm=block.pos_mm or (0, 0, 0))
        while frames == 0 or printed < frames:
            sample = await driver.next_sample(timeout_s)
            for handle in sample.handles:
                out.write(json.dumps(frame_record(sample, handle, base)) + "\n")
            out.flush()
            printed += 1


def frame_record(
    sample: TrackerSample, handle: HandleTransform, base: BaseFrame | None = None
) -> dict[str, Any]:
    """Build the JSON object of one handle in one sample."""
    from labd.hardware import HandleStatus, PortStatus
    from labd.model import bending_angles

    record: dict[str, Any] = {
        "frame": handle.frame if handle.frame is not None else sample.frame,
        "handle": handle.handle,
        "status": handle.status.name.lower(),
        "quat_wxyz": None,
        "pos_mm": None,
        "theta_rad": None,
        "phi_rad": None,
        "port_status": None if handle.port_status is None else int(handle.port_status),
        "out_of_volume": bool(
            handle.port_status is not None and handle.port_status & PortStatus.OUT_OF_VOLUME
        ),
        "system_status": int(sample.system_status),
    }
    if handle.status is HandleStatus.VALID and handle.quat_wxyz is not None:
        theta, phi = bending_angles(handle.quat_wxyz, base)
        record.update(
            quat_wxyz=list(handle.quat_wxyz),
            pos_mm=list(handle.pos_mm or ()),
            theta_rad=theta,
            phi_rad=phi,
        )
    return record
