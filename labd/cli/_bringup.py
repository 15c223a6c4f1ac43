"""``labd bringup PROFILE``: the first-day check of a bench, step by step, with a report.

Each step prints one line, ``[PASS]`` or ``[FAIL]`` (or ``[SKIP]``), what it measured, and
on failure what to do next; slow steps print progress lines (``...``) while they run. The
steps, in order:

1. the tracker: found at which speed and firmware, the link's latency;
2. its sensors: the handles enabled, those left out and why, a valid frame in the volume
   (which registers the base frame, the robot straight and vented);
3. the board: it answers, its protocol version and the reset reason it latched;
4. the pressure monitors read about 0 bar with the chambers vented;
5. each chamber pulsed alone at a low pressure: the monitor's pressure, and the tracker's
   answer: the tip must bend (sign) towards that chamber's direction of (1) (plane), which
   checks the tubing (which output feeds which chamber) and the tracker's registration;
6. the board's watchdog: the outputs left alone, the board must vent within its timeout.

Steps 5 and 6 pressurise the robot. On a ``bench`` profile they run only after ``--yes`` or
the word ``pressurise`` typed at the prompt; an ``emulated`` profile runs its bench (the
simulated plant behind the device emulators) in a child process, as ``labd serve`` does.
The report (``--report``, JSON) holds every step's measurements. Exit status: 0 when every
step passed, 1 when one failed or was skipped, 2 for a profile that cannot be brought up.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

_NAME = "bringup"


def register(subparsers: Any) -> None:
    """Add the ``bringup`` sub-command."""
    parser = subparsers.add_parser(
        _NAME, help="guided first-day check of a bench: tracker, board, chambers, watchdog",
        description="The first-day check of a bench, step by step, with a JSON report.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join((__doc__ or "").split("\n\n")[1:]))
    parser.add_argument("profile", help="hardware profile name or path (emulated or bench)")
    parser.add_argument("--yes", action="store_true",
                        help="pressurise the chambers without asking (on a bench profile)")
    parser.add_argument("--pressure", type=float, default=0.3, dest="pressure_bar",
                        metavar="BAR", help="pulse pressure per chamber (default 0.3 bar)")
    parser.add_argument("--pulse", type=float, default=0.6, dest="pulse_s", metavar="S",
                        help="how long each chamber is held (default 0.6 s)")
    parser.add_argument("--report", type=Path, default=None, metavar="PATH",
                        help="where the JSON report goes (default: bringup-PROFILE.json)")
    parser.set_defaults(handler=run)



def run(args: argparse.Namespace, out: TextIO | None = None,
        ask: Callable[[str], str] | None = None) -> int:
    """The sub-command; returns its exit status (the steps load only now)."""
    from labd.cli._bringup_steps import run as run_steps

    return run_steps(args, out, ask)
