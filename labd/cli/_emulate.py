"""``labd emulate``: the emulated tracker and board on pseudo-terminals, until interrupted."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType
from typing import Any

from labd.core import ConfigError
from labd.emulators import Bench
from labd.profiles import load_profile


def register(subparsers: Any) -> None:
    """Add the ``emulate`` sub-command."""
    emulate = subparsers.add_parser(
        "emulate",
        help="serve an emulated Aurora and mbed board on ptys, fed by the simulated plant",
        description="Open one pseudo-terminal per device, print their paths as one JSON line "
        '({"tracker": ..., "board": ...}) and serve until SIGINT or SIGTERM.',
    )
    emulate.add_argument(
        "--profile", default="emulated", help="hardware profile name or path (default: emulated)"
    )
    emulate.set_defaults(handler=_emulate)


def _emulate(args: argparse.Namespace) -> int:
    try:
        profile = load_profile(args.profile)
        bench = Bench.from_profile(profile)
    except (ConfigError, ValueError) as exc:
        print(f"labd emulate: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def request_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with bench:
            print(bench.ports.to_json(), flush=True)
            stop.wait()
    except OSError as exc:
        print(f"labd emulate: cannot open the emulated devices: {exc}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
