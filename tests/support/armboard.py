"""The LPC1768 binary on the emulated chip (tests/support/lpc1768.py) as a board of labd's
tests: a :class:`~labd.emulators.FirmwareBoard` whose child process is the chip model."""

from __future__ import annotations

import contextlib
import os
import shlex
import sys
from pathlib import Path
from typing import Any

import lpc1768
from lpc1768 import DatasheetViolation

from labd.emulators import FirmwareBoard


class ArmBoard(FirmwareBoard):
    """The LPC1768 binary on the emulated chip, in a child process, as a board: what
    :class:`~labd.emulators.FirmwareBoard` offers for the host build (the child speaks its
    interface), plus the chip's own knobs and findings. ``stop()`` fails on a violation of the
    data sheet.

    ``trip_internal`` has no equivalent: the binary latches INTERNAL only from its output
    stage (:meth:`stop_pwm` and a command then)."""

    def __init__(self, *args: Any, build: Path, **kwargs: Any) -> None:
        # FirmwareBoard runs a program: a two-line launcher of the model, next to the build.
        launcher = build / "labd-board-emulated"
        text = (f"#!/bin/sh\nexec {shlex.quote(sys.executable)} "
                f"{shlex.quote(str(Path(lpc1768.__file__).resolve()))} "
                f"--build {shlex.quote(str(build.resolve()))} \"$@\"\n")
        if not launcher.exists() or launcher.read_text() != text:
            fresh = launcher.with_name(f"{launcher.name}.{os.getpid()}")
            fresh.write_text(text)
            fresh.chmod(0o755)
            fresh.replace(launcher)  # atomic: parallel workers never see half a file
        super().__init__(*args, binary=launcher, **kwargs)

    def chip(self) -> dict[str, Any]:
        """The model's view: violations, resets, clocks, pin volts, counters."""
        return self.control("chip")

    def stop_pwm(self) -> None:
        """PWM1's counter stops; its outputs freeze at their worst (high)."""
        self.control("stop-pwm")

    def stop_systick(self) -> None:
        """SysTick's enable bit is cleared, as a stray write would."""
        self.control("stop-systick")

    def spike(self, channel: int) -> None:
        """Every third conversion of ADC channel ``channel`` reads full scale."""
        self.control(f"spike {channel}")

    def stop(self) -> None:
        violations: list[str] = []
        if self.running:
            with contextlib.suppress(RuntimeError, ValueError):
                violations = list(self.chip()["violations"])
        super().stop()
        if violations:
            raise DatasheetViolation("; ".join(violations))

    def __enter__(self) -> ArmBoard:
        self.start()
        return self


