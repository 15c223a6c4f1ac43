"""Value types that cross layers: what a controller is given and what it asks for."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Measurement:
    """What the loop knows of the manipulator at one instant.

    ``theta`` [rad] is the tip rotation in the bending plane, ``theta_dot`` [rad/s] its rate,
    ``phi`` [rad] the direction of the bending plane. ``q`` and ``p`` (joint angles [rad] and
    momenta [N m s], shape (n,)) are the full state of Assumption 1: only a simulated plant has
    them; controllers that need them refuse measurements without.
    """

    theta: float
    theta_dot: float
    phi: float = 0.0
    q: npt.NDArray[np.float64] | None = None
    p: npt.NDArray[np.float64] | None = None

    @property
    def has_full_state(self) -> bool:
        """Whether ``q`` and ``p`` are both present."""
        return self.q is not None and self.p is not None

    def is_finite(self) -> bool:
        """Whether every number in it is finite."""
        scalars = (self.theta, self.theta_dot, self.phi)
        if not all(math.isfinite(x) for x in scalars):
            return False
        return all(v is None or bool(np.all(np.isfinite(v))) for v in (self.q, self.p))


@dataclass(frozen=True)
class Reference:
    """The regulation goal: desired tip rotation ``theta_d`` [rad].

    ``theta_star`` is the attainable equilibrium's tip angle of (26); ``None`` means
    ``theta_star = theta_d`` (tip-rotation goal, Remark 5).
    """

    theta_d: float
    theta_star: float | None = None

    @property
    def target(self) -> float:
        """``theta*``, defaulting to ``theta_d``."""
        return self.theta_d if self.theta_star is None else self.theta_star
