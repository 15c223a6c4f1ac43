"""The two boards labd's board tests run against: the Python emulator and the real firmware.

``firmware`` is the C firmware's host build (firmware/host over a pty, the same core as the
LPC1768 build): firmware in the loop. ``make -C firmware host`` runs once per session.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path
from typing import Any

from labd.emulators import BoardEmulator, FirmwareBoard

REPOSITORY = Path(__file__).resolve().parents[2]
FIRMWARE = REPOSITORY / "firmware"
HOST_BUILD = FIRMWARE / "build" / "host" / "labd-board"
BOARD_KINDS = ("emulator", "firmware")
#: The boards that run the C firmware.
FIRMWARE_KINDS = ("firmware",)

Board = BoardEmulator | FirmwareBoard


@functools.cache
def build_host_firmware() -> Path:
    """``make -C firmware host`` (incremental); returns the binary."""
    done = subprocess.run(["make", "-s", "-C", str(FIRMWARE), "host"], capture_output=True,
                          text=True, check=False)
    assert done.returncode == 0, f"make -C firmware host failed:\n{done.stdout}{done.stderr}"
    return HOST_BUILD


def make_board(kind: str, **kwargs: Any) -> Board:
    """A board of ``kind`` (not started): the emulator, or the firmware's host build."""
    if kind == "emulator":
        return BoardEmulator(**kwargs)
    if kind == "firmware":
        return FirmwareBoard(binary=build_host_firmware(), **kwargs)
    raise ValueError(f"unknown board kind {kind!r}")
