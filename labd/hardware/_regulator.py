"""Regulator calibration: chamber pressure [bar] <-> board output voltage [V], per channel.

Each Hoerbiger Tecno Basic proportional regulator is linear above a dead band:

    pressure_bar = gain_bar_per_v * (volts - offset_v)        for volts >= offset_v
    pressure_bar = 0                                          below (the regulator vents)

Zero pressure is sent as 0 V, not as ``offset_v``: a command of zero must vent the chamber
whatever the offset drifts to, and the board's vent state is 0 V on every channel.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from labd.model import Vector
from labd.profiles import RegulatorsProfile

#: The board's output range: the LPC1768 runs at 3.3 V.
FULL_SCALE_V = 3.3


@dataclass(frozen=True)
class RegulatorChannel:
    """Calibration of one regulator: dead band ``offset_v`` [V], slope ``gain_bar_per_v``."""

    offset_v: float
    gain_bar_per_v: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.offset_v) and self.offset_v >= 0):
            raise ValueError(f"offset_v must be finite and non-negative, got {self.offset_v}")
        if not (math.isfinite(self.gain_bar_per_v) and self.gain_bar_per_v > 0):
            raise ValueError(f"gain_bar_per_v must be positive, got {self.gain_bar_per_v}")

    def volts(self, pressure_bar: float) -> float:
        """Voltage [V] that makes the regulator deliver ``pressure_bar`` (0 bar -> 0 V)."""
        if not (math.isfinite(pressure_bar) and pressure_bar >= 0):
            raise ValueError(f"pressure must be finite and non-negative, got {pressure_bar} bar")
        if pressure_bar == 0:
            return 0.0
        return self.offset_v + pressure_bar / self.gain_bar_per_v

    def pressure_bar(self, volts: float) -> float:
        """Steady pressure [bar] the regulator delivers at ``volts`` [V]."""
        if not math.isfinite(volts):
            raise ValueError(f"voltage must be finite, got {volts} V")
        return max(0.0, self.gain_bar_per_v * (volts - self.offset_v))


@dataclass(frozen=True)
class RegulatorCalibration:
    """The three channels of the board, and the output range they share.

    ``volts`` refuses pressures the outputs cannot reach (ValueError): the pressure limits
    are applied before, so an unreachable pressure is a bug or a wrong profile, never
    something to clip silently.
    """

    channels: tuple[RegulatorChannel, RegulatorChannel, RegulatorChannel]
    full_scale_v: float = FULL_SCALE_V

    def __post_init__(self) -> None:
        if len(self.channels) != 3:
            raise ValueError(f"three regulator channels needed, got {len(self.channels)}")
        if not (math.isfinite(self.full_scale_v) and self.full_scale_v > 0):
            raise ValueError(f"full_scale_v must be positive, got {self.full_scale_v}")
        for index, channel in enumerate(self.channels):
            if channel.offset_v >= self.full_scale_v:
                raise ValueError(f"channel {index}: offset_v is at or above full scale")

    @classmethod
    def from_profile(cls, profile: RegulatorsProfile) -> RegulatorCalibration:
        """Build the calibration a profile's ``[regulators]`` table describes."""
        a, b, c = (RegulatorChannel(ch.offset_v, ch.gain_bar_per_v) for ch in profile.channels)
        return cls(channels=(a, b, c), full_scale_v=profile.full_scale_v)

    @classmethod
    def nominal(cls, offset_v: float = 0.1, gain_bar_per_v: float = 1.0) -> RegulatorCalibration:
        """Three identical channels (tests, emulators)."""
        channel = RegulatorChannel(offset_v, gain_bar_per_v)
        return cls(channels=(channel, channel, channel))

    def max_pressure_bar(self) -> Vector:
        """Pressure [bar] each channel reaches at full scale, shape (3,)."""
        return np.array([ch.pressure_bar(self.full_scale_v) for ch in self.channels])

    def volts(self, pressures_bar: Sequence[float] | Vector) -> Vector:
        """Output voltages [V], shape (3,), for chamber pressures ``(P0, P1, P2)`` [bar]."""
        pressures = np.asarray(pressures_bar, dtype=np.float64).reshape(3)
        return np.array(self.volts_of(float(pressures[0]), float(pressures[1]),
                                      float(pressures[2])))

    def volts_of(self, p0: float, p1: float, p2: float) -> tuple[float, float, float]:
        """``volts`` on three floats, with no numpy (the sim rig's every tick)."""
        a, b, c = self.channels
        out = (a.volts(p0), b.volts(p1), c.volts(p2))
        if max(out) > self.full_scale_v:
            raise ValueError(f"pressures {[p0, p1, p2]} bar need {list(out)} V, beyond full "
                             f"scale {self.full_scale_v} V")
        return out

    def pressures_bar(self, volts: Sequence[float] | Vector) -> Vector:
        """Steady chamber pressures [bar], shape (3,), at output voltages ``volts`` [V]."""
        v = np.asarray(volts, dtype=np.float64).reshape(3)
        return np.array([ch.pressure_bar(float(x)) for ch, x in zip(self.channels, v, strict=True)])
