"""The one synchronous interface every control law offers the loop.

Each law is written once, as a continuous-time system with an explicit state vector ``x``:
``output(x, measurement, reference)`` gives ``u`` and ``state_rate(x, ...)`` gives ``x'``.
The loop calls ``update(t, dt, measurement, reference)``, which applies the output for the
period and advances ``x`` by one step; the offline simulator instead integrates ``x``
together with the plant (the paper's simulations use continuous full-state feedback; with
its gains the derivative term acting on the light tip link makes a mode near -7e4 1/s, so a
sampled version needs a fast loop: about 50 kHz with exact thetadot, 250 Hz behind the
daemon's 8 Hz thetadot filter, by the linearised loop's analysis).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from labd.core import Measurement, MeasurementError, Reference
from labd.model import Vector


@dataclass(frozen=True)
class ControlOutput:
    """What one evaluation of a law produced.

    ``u`` [N m] is the bending moment to apply, already within the law's output limits;
    ``terms`` are its named parts (before limiting), e.g. ``u_es``, ``u_di``, ``u_tilde``;
    ``estimate`` is the law's disturbance estimate (d0~, the mean estimate xi, or the
    PID's integral term), ``None`` when it has none.
    """

    u: float
    terms: dict[str, float] = field(default_factory=dict)
    estimate: float | None = None
    saturated: bool = False


@dataclass(frozen=True)
class OutputLimits:
    """Bounds on ``u`` [N m]: the real input is a pressure, so ``u >= 0`` by default."""

    lower: float = 0.0
    upper: float = math.inf

    def __post_init__(self) -> None:
        if math.isnan(self.lower) or math.isnan(self.upper) or self.lower > self.upper:
            raise ValueError(f"invalid output limits [{self.lower}, {self.upper}]")

    def clamp(self, u: float) -> tuple[float, bool]:
        """``u`` clamped into the limits, and whether it had to be."""
        limited = min(max(u, self.lower), self.upper)
        return limited, limited != u


class Controller(ABC):
    """A control law: ``reset`` at arming, then ``update`` once per control period.

    Laws are pure and synchronous (no clock, no I/O): the caller passes ``t`` and ``dt``.
    """

    #: Whether the law needs the full state (q, p) of Assumption 1.
    needs_full_state: bool = False
    kind: str = ""

    def __init__(self, limits: OutputLimits | None = None) -> None:
        self.limits = limits if limits is not None else OutputLimits()
        self.state: Vector = np.zeros(0)

    def check(self, measurement: Measurement) -> None:
        """Refuse measurements the law cannot run on."""
        if self.needs_full_state and not measurement.has_full_state:
            raise MeasurementError(
                f"the {self.kind} law needs the full state (q, p) (Assumption 1); "
                "this measurement has only theta and theta_dot"
            )
        if not measurement.is_finite():
            raise MeasurementError("measurement contains non-finite values")

    def reset(self, measurement: Measurement, u_applied: float = 0.0) -> None:
        """Restart integrators and estimates from the measured state (bumpless arming).

        ``u_applied`` is the input the manipulator was under (0 with the chambers vented).
        """
        self.check(measurement)
        self.state = self.initial_state(measurement, u_applied)

    def update(
        self, t: float, dt: float, measurement: Measurement, reference: Reference
    ) -> ControlOutput:
        """Compute ``u`` for the period starting at ``t`` [s] and lasting ``dt`` [s].

        The state advances by forward Euler as if ``u`` were applied as computed (offline
        simulation, unbounded actuators). A loop whose actuators may saturate calls
        :meth:`propose`, limits, then :meth:`advance` with what it really applied.
        """
        out = self.propose(measurement, reference)
        self.advance(dt, measurement, reference, out.u)
        return out

    def propose(self, measurement: Measurement, reference: Reference) -> ControlOutput:
        """``u`` for the present state, without advancing it (checks the measurement)."""
        self.check(measurement)
        return self.output(self.state, measurement, reference)

    def advance(
        self, dt: float, measurement: Measurement, reference: Reference, u_applied: float
    ) -> None:
        """Advance the state over ``dt`` [s] under the input actually applied [N m].

        Feeding back the applied (saturated, slew-limited) input is the anti-windup: an
        integrator or an estimate then tracks what the plant really got, not a request the
        actuators could not meet.
        """
        self.state = self.state + dt * self.state_rate(self.state, measurement, reference,
                                                       u_applied)

    def limited(self, u: float) -> tuple[float, bool]:
        """``u`` within the output limits."""
        return self.limits.clamp(u)

    @abstractmethod
    def initial_state(self, measurement: Measurement, u_applied: float) -> Vector:
        """The state ``x`` to start from at the measured state."""

    @abstractmethod
    def output(self, x: Vector, measurement: Measurement, reference: Reference) -> ControlOutput:
        """``u`` for state ``x`` (pure: does not change the controller)."""

    @abstractmethod
    def state_rate(
        self, x: Vector, measurement: Measurement, reference: Reference, u: float
    ) -> Vector:
        """``x'`` given the applied input ``u`` (pure)."""

    @abstractmethod
    def feedback_slopes(self) -> tuple[float, float]:
        """``(du/dtheta, du/dthetadot)`` of the law's static part, for stiff integrators."""

    @abstractmethod
    def gains(self) -> dict[str, float]:
        """The law's gains by the paper's names."""

    def settings(self) -> dict[str, str]:
        """The law's named settings that are not gains (e.g. where an estimate starts)."""
        return {}
