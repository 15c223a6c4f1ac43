"""The boards labd's board tests run against: the Python emulator and the real firmware.

``firmware`` is the C firmware's host build (firmware/host over a pty, the same core as the
LPC1768 build): firmware in the loop. ``make -C firmware host`` runs once per session.
``lpc1768`` is the flashed binary itself on an emulated LPC1768 (tests/support/lpc1768.py);
it is slower than real time's needs allow for the whole suite, so a chosen set runs on it.
"""

from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path
from typing import Any

from armboard import ArmBoard

from labd.emulators import BoardEmulator, FirmwareBoard

REPOSITORY = Path(__file__).resolve().parents[2]
FIRMWARE = REPOSITORY / "firmware"
HOST_BUILD = FIRMWARE / "build" / "host" / "labd-board"
LPC1768_BUILD = FIRMWARE / "build" / "lpc1768"
BOARD_KINDS = ("emulator", "firmware")
#: The boards that run the C firmware: its host build, and the .bin on the emulated chip.
FIRMWARE_KINDS = ("firmware", "lpc1768")

Board = BoardEmulator | FirmwareBoard | ArmBoard


@functools.cache
def build_host_firmware() -> Path:
    """``make -C firmware host`` (incremental); returns the binary."""
    done = subprocess.run(["make", "-s", "-C", str(FIRMWARE), "host"], capture_output=True,
                          text=True, check=False)
    assert done.returncode == 0, f"make -C firmware host failed:\n{done.stdout}{done.stderr}"
    return HOST_BUILD


@functools.cache
def build_lpc1768_firmware() -> Path:
    """``make -C firmware lpc1768`` (incremental); returns the build folder.
    ``$LABD_LPC1768_BUILD`` names another build folder instead (to try an older binary)."""
    if os.environ.get("LABD_LPC1768_BUILD"):
        return Path(os.environ["LABD_LPC1768_BUILD"])
    done = subprocess.run(["make", "-s", "-C", str(FIRMWARE), "lpc1768"], capture_output=True,
                          text=True, check=False)
    assert done.returncode == 0, f"make -C firmware lpc1768 failed:\n{done.stdout}{done.stderr}"
    return LPC1768_BUILD


def make_board(kind: str, **kwargs: Any) -> Board:
    """A board of ``kind`` (not started): the emulator, the firmware's host build, or the
    LPC1768 binary on the emulated chip."""
    if kind == "emulator":
        return BoardEmulator(**kwargs)
    if kind == "firmware":
        return FirmwareBoard(binary=build_host_firmware(), **kwargs)
    if kind == "lpc1768":
        return ArmBoard(build=build_lpc1768_firmware(), **kwargs)
    raise ValueError(f"unknown board kind {kind!r}")
