"""What ``labd probe-board`` and ``labd probe-tracker`` share: the parser, the port, numbers."""

from __future__ import annotations

import argparse
from typing import Any


def add_probe_parser(subparsers: Any, name: str, summary: str, doc: str | None,
                     port_help: str) -> argparse.ArgumentParser:
    """The sub-command ``name``: its summary, its module's first paragraph, the serial port."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        name, help=summary, description=doc.split("\n\n")[0] if doc else None)
    parser.add_argument("url", help=port_help)
    return parser


def positive_float(text: str) -> float:
    """An argument that must be a number above 0."""
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """An argument that must be a number, 0 or more."""
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """An argument that must be a whole number, 0 or more."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value
