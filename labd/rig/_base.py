"""The rig seam: the device set a hardware profile names, behind one small interface.

The loop calls, once per tick and never awaiting: ``advance`` (a simulated plant catches up
with the clock), ``read`` (the newest tracker sample, already taken by a reader task),
``actuate`` or ``vent`` (queue the next command), and ``problem`` (a device-level fault).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from labd.model import Disturbance, Vector


@dataclass(frozen=True)
class RigSample:
    """One tracker sample turned into bending angles.

    ``received_s`` is on the rig's clock (the loop's monotonic clock); ``valid`` is False when
    the sensor is missing, disabled or out of volume (``problem`` says which); ``frame`` is
    the tracker's frame number (``None`` for a simulated plant). ``q`` and ``p`` are the full
    state, which only a simulated plant provides.
    """

    received_s: float
    theta: float
    phi: float
    valid: bool = True
    frame: int | None = None
    q: Vector | None = None
    p: Vector | None = None
    tip_mm: tuple[float, float, float] | None = None
    problem: str | None = None


@dataclass(frozen=True)
class Actuation:
    """What was sent to the regulators: pressures [bar] and the volts that encode them."""

    pressures_bar: tuple[float, float, float]
    voltages_v: tuple[float, float, float]


VENTED = Actuation((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


class Rig(ABC):
    """A simulated plant, the emulated bench or the real bench."""

    simulated: bool = True
    #: The plant's joint count when the rig knows the joints (simulation), else 0.
    joints: int = 0
    #: Whether a simulated plant behind the rig takes a disturbance by message (emulated bench).
    takes_disturbance: bool = False

    async def set_disturbance_after(self, disturbance: Disturbance) -> Disturbance:
        """Attach ``disturbance`` to the plant, its ``onset_s`` counted from now; the result.

        Only for rigs with ``takes_disturbance``; ``ValueError`` if the plant refuses it.
        """
        raise NotImplementedError(f"{type(self).__name__} has no simulated plant to disturb")

    async def start(self) -> None:  # noqa: B027 (a simulated rig has nothing to open)
        """Open the devices and begin sampling."""

    async def stop(self) -> None:  # noqa: B027
        """Vent and close the devices."""

    def request_arm(self) -> None:
        """Start making the actuators ready for commands (e.g. clear a board's latched faults)."""
        return None

    def arm_ready(self) -> bool:
        """Whether the actuators accept commands now."""
        return True

    def advance(self, now_s: float) -> None:
        """Let a simulated plant catch up with the loop's clock (no-op on real devices)."""
        return None

    def prepare(self, until_s: float) -> bool:
        """Between ticks: compute a simulated plant's motion until ``until_s`` (the next tick).

        Returns whether it computed anything (real devices move by themselves: False).
        """
        return False

    def rehearse(self, now_s: float) -> None:
        """A dry run of the work the next tick's ``advance`` will do, changing nothing.

        Called just before a tick to warm the CPU's caches (the sim rig steps its plant on a
        scratch copy); rigs with no work of their own in a tick do nothing.
        """
        return None

    @abstractmethod
    def read(self) -> RigSample | None:
        """The newest sample, or ``None`` if none has arrived yet. Never waits."""

    @abstractmethod
    def actuate(self, pressures_bar: Vector | tuple[float, float, float]) -> Actuation:
        """Queue chamber pressures [bar], shape (3,); returns what was sent. Never waits."""

    @abstractmethod
    def vent(self) -> Actuation:
        """Command all chambers to 0 bar at once. Never waits."""

    def problem(self) -> str | None:
        """A device-level fault in words (board silent or tripped, tracker gone), or ``None``."""
        return None

    def measured_pressures_bar(self) -> tuple[float, float, float] | None:
        """The chambers' measured pressures [bar] (NaN: not monitored); None: none measured."""
        return None


def as_triple(values: Vector | tuple[float, float, float]) -> tuple[float, float, float]:
    """Three floats from an array of shape (3,) or a tuple of three."""
    if type(values) is tuple and len(values) == 3:  # the loop's tick: no numpy
        return float(values[0]), float(values[1]), float(values[2])
    a = np.asarray(values, dtype=np.float64).reshape(3)
    return float(a[0]), float(a[1]), float(a[2])
