"""Compact law (29): needs only theta and thetadot (used in the paper's experiments).

    u  = (k/n) theta - kp km (theta - theta_d) - (kv/km) thetadot + u~
    u~ = xi + kp km (theta* - theta_d) - km gamma (theta - theta*)
    xi' = alpha (-(k/n) theta - (D0/n) thetadot + u - xi)

``n`` is the law's own parameter (the experiments use 3 and 30), not the number of joints
of any model. ``xi`` is the quasi-static estimate of the mean disturbance ``G+ d``. The
sign of the gamma term follows (26): the extracted text of (29) disagrees with it, and
(26) is the one the stability proof of Proposition 3 uses. While ``u`` is not limited it
contains ``xi`` itself and the ``xi`` terms cancel: ``xi`` is then a pure integrator, so the
loop's forward-Euler step is exact for any ``alpha dt``.

Where ``xi`` starts is a setting, not a gain (the paper does not say): ``"bumpless"`` (the
daemon's default) starts it at the quasi-static balance of the measured state under the input
being applied, so arming at rest starts with the weight already compensated; ``"zero"``
starts it at 0, as an integrator left at its initial value would, and the estimate then has
to learn the weight at the rate ``alpha``. With ``"zero"`` and ``alpha = 0`` (and
``gamma = 0``, ``theta* = theta_d``) ``u~`` stays 0: (29) without its compensation term.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

from labd.control._base import Controller, ControlOutput, OutputLimits
from labd.core import Measurement, Reference
from labd.model import Vector

EstimateStart = Literal["bumpless", "zero"]
#: Where ``xi`` may start when the law is armed (see the module's docstring).
ESTIMATE_STARTS: tuple[str, ...] = get_args(EstimateStart)


class CompactController(Controller):
    """Law (29) with its own ``n``, nominal stiffness ``k`` and damping ``D0``; state ``[xi]``."""

    needs_full_state = False
    kind = "compact"

    def __init__(
        self,
        *,
        k: float,
        D0: float,
        kv: float,
        kp: float,
        km: float,
        alpha: float,
        n: int,
        gamma: float = 0.0,
        limits: OutputLimits | None = None,
        estimate_start: EstimateStart = "bumpless",
    ) -> None:
        super().__init__(limits)
        if estimate_start not in ESTIMATE_STARTS:
            raise ValueError(f"estimate_start must be one of {', '.join(ESTIMATE_STARTS)}, "
                             f"got {estimate_start!r}")
        if km <= 0:
            raise ValueError(f"km must be positive, got {km}")
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        self.k, self.D0 = k, D0
        self.kv, self.kp, self.km, self.alpha, self.gamma, self.n = kv, kp, km, alpha, gamma, n
        self.estimate_start: EstimateStart = estimate_start
        self.state = np.zeros(1)

    def settings(self) -> dict[str, str]:
        """``estimate_start``."""
        return {"estimate_start": self.estimate_start}

    def gains(self) -> dict[str, float]:
        """``kv, kp, km, alpha, gamma, n``."""
        return {"kv": self.kv, "kp": self.kp, "km": self.km, "alpha": self.alpha,
                "gamma": self.gamma, "n": float(self.n)}

    def feedback_slopes(self) -> tuple[float, float]:
        """``du/dtheta = k/n - kp km - km gamma``, ``du/dthetadot = -kv/km``."""
        return self.k / self.n - self.kp * self.km - self.km * self.gamma, -self.kv / self.km

    def initial_state(self, measurement: Measurement, u_applied: float) -> Vector:
        """``xi`` at the measured state's quasi-static balance under ``u_applied``, or at 0."""
        if self.estimate_start == "zero":
            return np.zeros(1)
        return np.array([u_applied - self.k / self.n * measurement.theta])

    def output(self, x: Vector, measurement: Measurement, reference: Reference) -> ControlOutput:
        """(29) for ``x = [xi]``."""
        theta, theta_dot = measurement.theta, measurement.theta_dot
        theta_d, theta_star = reference.theta_d, reference.target
        u_es = self.k / self.n * theta - self.kp * self.km * (theta - theta_d)
        u_di = -(self.kv / self.km) * theta_dot
        u_tilde = (
            float(x[0])
            + self.kp * self.km * (theta_star - theta_d)
            - self.km * self.gamma * (theta - theta_star)
        )
        u, saturated = self.limited(u_es + u_di + u_tilde)
        return ControlOutput(
            u=u,
            terms={"u_es": u_es, "u_di": u_di, "u_tilde": u_tilde},
            estimate=float(x[0]),
            saturated=saturated,
        )

    def state_rate(
        self, x: Vector, measurement: Measurement, reference: Reference, u: float
    ) -> Vector:
        """``xi'`` with the applied input ``u``."""
        balance = u - self.k / self.n * measurement.theta - self.D0 / self.n * measurement.theta_dot
        return np.array([self.alpha * (balance - float(x[0]))])
