"""Shared by every test folder: tests/support (the `labd serve` subprocess helper) importable."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent / "support"))
