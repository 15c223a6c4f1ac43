"""Fixtures of the bad-input and security tests: `labd serve` as a user runs it."""

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))

from served import Served


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    """A fresh `labd serve --profile sim --no-viz` on a free loopback port, IDLE."""
    with Served(tmp_path) as daemon:
        yield daemon
