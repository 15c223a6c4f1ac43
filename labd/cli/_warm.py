"""``labd warm``: compile the simulator's kernel and the sweep's integrator now, once.

``scripts/setup`` does this for a checkout; a wheel's users run it once after installing, so
that no ``labd serve``, ``simulate`` or ``sweep`` pays the compile (about a minute) itself.
Compiled code is cached by numba (beside the package, or in its user cache when that folder is
read-only); a second ``labd warm`` only loads it.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any


def register(subparsers: Any) -> None:
    """Add the ``warm`` sub-command."""
    warm = subparsers.add_parser(
        "warm", help="compile the simulator's kernel and the sweep's integrator now (once "
        "after an install)",
        description="Compiles (or, when already compiled, loads) the simulator's kernel and "
        "the sweep's integrator, saying how long each took, so that the first labd serve, "
        "simulate or sweep starts at once. scripts/setup runs it for a checkout; run it "
        "once after installing a wheel.")
    warm.set_defaults(handler=_warm)


def _say(text: str) -> None:
    print(f"labd warm: {text}", file=sys.stderr, flush=True)


def _kernel() -> None:
    from labd.plant import kernel

    kernel.warm()


def _sweep() -> None:
    from labd.sweep import warm

    warm()


def _warm(args: argparse.Namespace) -> int:
    from labd.rig import announce_if_slow

    for what, work, typical in (
            ("the simulator's kernel", _kernel, "about a minute"),
            ("the sweep's integrator", _sweep, "about half a minute")):
        started = time.monotonic()
        announce_if_slow(work, _say, f"compiling {what}", f"once after an install, {typical}",
                         after_s=1.0)
        _say(f"{what} is ready ({time.monotonic() - started:.1f} s)")
    return 0
