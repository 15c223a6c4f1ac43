"""Energy-shaping law (10) with (15), (16), (26) and the I&I estimate (5) or (9).

    u    = u_es + u_di + u~
    u_es = (k/n) theta - kp km (theta - theta_d)                           (15)
    u_di = -(kv/km) thetadot                                               (16)
    u~   = G+ d~ + kp km (theta* - theta_d) - km gamma (theta - theta*)    (26)

Appendix B offers two other shaping terms in place of (15), with ``q_d = theta_d / n``:
    linear     u_es1 = (k/2)(theta - (n-2) q_d) - kp km (theta - n q_d)          (B4.a)
    nonlinear  u_es2 = (k/n) theta - kp km (theta - n q_d) / ((theta - n q_d)^2 + 1)  (B4.b)
"""

from __future__ import annotations

from typing import Literal

from labd.control._base import Controller, ControlOutput, OutputLimits
from labd.control._estimators import StructuredEstimator, UnstructuredEstimator
from labd.core import Measurement, MeasurementError, Reference
from labd.model import Chain, Disturbance, Vector

EstimatorKind = Literal["structured", "unstructured"]
ShapingKind = Literal["standard", "linear", "nonlinear"]


def shaping_term(
    shaping: ShapingKind, k: float, n: int, kp: float, km: float, theta: float, theta_d: float
) -> float:
    """``u_es`` by (15), (B4.a) or (B4.b) [N m]."""
    error = theta - theta_d
    if shaping == "standard":
        return k / n * theta - kp * km * error
    if shaping == "linear":
        q_d = theta_d / n
        return k / 2 * (theta - (n - 2) * q_d) - kp * km * error
    if shaping == "nonlinear":
        return k / n * theta - kp * km * error / (error * error + 1.0)
    raise ValueError(f"unknown shaping term {shaping!r}")


class EnergyShapingController(Controller):
    """Law (10)+(15)+(16)+(26) on the full state, with an I&I disturbance estimate.

    ``model`` is the controller's own chain (its k, D0, M(q)); ``direction`` is the known
    ``f`` for the structured estimate (5), and the least-squares read-out of the
    unstructured one (9).
    """

    needs_full_state = True
    kind = "energy_shaping"

    def __init__(
        self,
        model: Chain,
        *,
        kv: float,
        kp: float,
        km: float,
        alpha: float,
        gamma: float = 0.0,
        estimator: EstimatorKind = "unstructured",
        direction: Disturbance | None = None,
        shaping: ShapingKind = "standard",
        limits: OutputLimits | None = None,
    ) -> None:
        super().__init__(limits)
        if km <= 0:
            raise ValueError(f"km must be positive (Md = km M), got {km}")
        if estimator == "structured" and (direction is None or direction.kind == "none"):
            raise ValueError("the structured estimate (5) needs a known disturbance direction f")
        self.model = model
        self.kv, self.kp, self.km, self.alpha, self.gamma = kv, kp, km, alpha, gamma
        self.estimator_kind: EstimatorKind = estimator
        self.shaping: ShapingKind = shaping
        self.estimator: StructuredEstimator | UnstructuredEstimator
        if estimator == "structured":
            assert direction is not None
            self.estimator = StructuredEstimator(model, direction, alpha)
        elif estimator == "unstructured":
            self.estimator = UnstructuredEstimator(model, alpha, direction)
        else:
            raise ValueError(f"unknown estimator {estimator!r}")

    def gains(self) -> dict[str, float]:
        """``kv, kp, km, alpha, gamma``."""
        return {"kv": self.kv, "kp": self.kp, "km": self.km, "alpha": self.alpha,
                "gamma": self.gamma}

    def feedback_slopes(self) -> tuple[float, float]:
        """``du/dtheta = k/n - kp km - km gamma``, ``du/dthetadot = -kv/km``."""
        return (self.model.stiffness / self.model.n - self.kp * self.km - self.km * self.gamma,
                -self.kv / self.km)

    def initial_state(self, measurement: Measurement, u_applied: float) -> Vector:
        """The estimate restarts at zero from the measured (q, p)."""
        q, p = _full_state(measurement)
        return self.estimator.initial_state(q, p)

    def output(self, x: Vector, measurement: Measurement, reference: Reference) -> ControlOutput:
        """(10) for estimator state ``x``."""
        q, p = _full_state(measurement)
        n, k = self.model.n, self.model.stiffness
        theta, theta_d, theta_star = measurement.theta, reference.theta_d, reference.target
        u_es = shaping_term(self.shaping, k, n, self.kp, self.km, theta, theta_d)
        u_di = -(self.kv / self.km) * measurement.theta_dot
        u_tilde = (
            float(self.estimator.disturbance(x, q, p).mean())
            + self.kp * self.km * (theta_star - theta_d)
            - self.km * self.gamma * (theta - theta_star)
        )
        u, saturated = self.limited(u_es + u_di + u_tilde)
        return ControlOutput(
            u=u,
            terms={"u_es": u_es, "u_di": u_di, "u_tilde": u_tilde},
            estimate=self.estimator.estimate(x, q, p),
            saturated=saturated,
        )

    def state_rate(
        self, x: Vector, measurement: Measurement, reference: Reference, u: float
    ) -> Vector:
        """The I&I estimator's ``r'``."""
        q, p = _full_state(measurement)
        return self.estimator.rate(x, q, p, u)


def _full_state(measurement: Measurement) -> tuple[Vector, Vector]:
    if measurement.q is None or measurement.p is None:
        raise MeasurementError("the energy-shaping law needs the full state (q, p)")
    return measurement.q, measurement.p
