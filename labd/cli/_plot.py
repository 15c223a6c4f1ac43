"""``labd plot RUN``: PNG panels of a recorded run, laid out like the paper's figures."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the ``plot`` sub-command."""
    plot = subparsers.add_parser(
        "plot", help="draw a recorded run as PNG panels (rotation, input, estimate, pressures)",
        description="Draws a recorded run (an id under the data folder, or a run folder) as "
        "PNG panels laid out like the paper's figures, and prints the files' paths.")
    plot.add_argument("run", help="run id (under the data folder) or a run folder's path")
    plot.add_argument("--out", type=Path, default=None,
                      help="output folder (default: the run's figures/ folder)")
    plot.add_argument("--data-dir", type=Path, default=None,
                      help="data folder holding runs/ (default: $LABD_DATA_DIR, else ./data, "
                           "as labd serve)")
    plot.set_defaults(handler=_plot)


def default_data_dir() -> Path:
    """Where ``labd serve`` records: ``$LABD_DATA_DIR``, else ``./data``."""
    return Path(os.environ.get("LABD_DATA_DIR", "") or Path.cwd() / "data")


def _plot(args: argparse.Namespace) -> int:
    from labd.runs import EmptyRun, RunNotFound, render_run_figures

    try:
        run_dir = _resolve(args.run, args.data_dir or default_data_dir())
        paths = render_run_figures(run_dir, args.out)
    except (RunNotFound, EmptyRun) as exc:
        print(f"labd plot: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"labd plot: cannot write the figures: {exc}", file=sys.stderr)
        return 1
    for path in paths:
        print(path)
    return 0


def _resolve(run: str, data_dir: Path) -> Path:
    """A run folder from an id or a path (a path wins when both could match)."""
    from labd.runs import RunFolders, RunNotFound

    candidate = Path(run)
    if candidate.is_dir():
        return candidate
    try:
        return RunFolders(data_dir).run_dir(run)
    except RunNotFound:
        if os.sep in run or run.startswith("."):
            raise RunNotFound(f"no run folder {run}") from None
        raise RunNotFound(f"no run {run!r} in {data_dir / 'runs'}") from None
