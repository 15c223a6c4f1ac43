"""``labd emulate``: the emulated tracker and board on pseudo-terminals, until interrupted."""

from __future__ import annotations

import argparse
import sys
import threading
from typing import Any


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
    from labd.core import ConfigError
    from labd.emulators import serve_bench
    from labd.profiles import load_profile

    try:
        profile = load_profile(args.profile)
    except ConfigError as exc:
        print(f"labd emulate: {exc}", file=sys.stderr)
        return 2
    return serve_bench(profile, threading.Event(), "labd emulate")
