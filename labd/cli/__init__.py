"""The ``labd`` command line: one module per sub-command, each with ``register(subparsers)``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from types import ModuleType

from labd.cli import (
    _bringup,
    _emulate,
    _export,
    _identify,
    _plot,
    _probe_board,
    _probe_tracker,
    _remote,
    _serve,
    _simulate,
    _sweep,
)
from labd.core import version_line

_COMMANDS: tuple[ModuleType, ...] = (
    _serve, _simulate, _emulate, _probe_tracker, _probe_board, _plot, _sweep,
    _identify, _export, _remote, _bringup,
)


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every sub-command registered."""
    parser = argparse.ArgumentParser(
        prog="labd", description="Lab-control daemon for pneumatic soft continuum manipulators."
    )
    parser.add_argument("--version", action="version", version=version_line())
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in _COMMANDS:
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``labd`` script; returns the process exit code."""
    args = build_parser().parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    try:
        return handler(args)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
