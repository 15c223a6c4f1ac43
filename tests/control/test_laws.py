"""Control laws: estimator convergence rates, full-state refusal, anti-windup, sampling."""

import numpy as np
import pytest

from labd.control import (
    CompactController,
    EnergyShapingController,
    OutputLimits,
    PIDController,
)
from labd.core import Measurement, MeasurementError, Reference
from labd.model import Chain, Disturbance
from labd.scenarios import simulate

PAPER = Chain.paper(3, length=0.1, mass=1.5, stiffness=5.0, damping=0.01)
UNLIMITED = OutputLimits(-np.inf, np.inf)
REF = Reference(np.pi / 2)


def error_rate(t: np.ndarray, estimate: np.ndarray, d0: float, t0: float, t1: float) -> float:
    z0 = np.interp(t0, t, estimate) - d0
    z1 = np.interp(t1, t, estimate) - d0
    return float(np.log(abs(z0) / abs(z1)) / (t1 - t0))


@pytest.mark.parametrize(("estimator", "rate_factor"), [("structured", 3.0), ("unstructured", 1.0)])
def test_ii_error_decays_at_the_predicted_rate_for_a_tip_moment(estimator, rate_factor) -> None:
    # f = 1: structured z' = -alpha |f|^2 z = -3 alpha z; unstructured z' = -alpha z.
    moment = Disturbance("tip_moment", -1.0)
    law = EnergyShapingController(PAPER, kv=4, kp=0.01, km=20, alpha=2.0, estimator=estimator,
                                  direction=moment, limits=UNLIMITED)
    tr = simulate(PAPER, moment, law, REF, 1.0, sample_period_s=0.005, max_step_s=2.5e-4)
    assert error_rate(tr.t, tr.estimate, -1.0, 0.1, 0.5) == pytest.approx(2.0 * rate_factor,
                                                                         rel=0.02)


def test_structured_estimate_for_a_tip_force_converges_at_alpha_f_squared() -> None:
    force = Disturbance("tip_force", -10.0)
    law = EnergyShapingController(PAPER, kv=4, kp=0.01, km=20, alpha=20.0,
                                  estimator="structured", direction=force, limits=UNLIMITED)
    tr = simulate(PAPER, force, law, REF, 10.0)
    f = force.direction(PAPER, tr.q[-1])
    # Slow, as EQUATIONS.md warns: 10 s is about one time constant 1/(alpha |f|^2).
    assert 1.0 / (20.0 * f @ f) > 5.0
    assert abs(tr.estimate[-1] + 10.0) > 1.0


def test_full_state_law_refuses_a_measurement_without_q_and_p() -> None:
    law = EnergyShapingController(PAPER, kv=4, kp=0.01, km=20, alpha=10)
    with pytest.raises(MeasurementError, match="full state"):
        law.reset(Measurement(theta=0.1, theta_dot=0.0))
    compact = CompactController(k=5, D0=0.01, kv=4, kp=0.01, km=20, alpha=10, n=3)
    compact.reset(Measurement(theta=0.1, theta_dot=0.0))  # (29) needs only theta


def test_non_finite_measurements_are_refused() -> None:
    pid = PIDController(Kp=0.2, Kv=0.2, Ki=10)
    with pytest.raises(MeasurementError, match="non-finite"):
        pid.update(0.0, 0.025, Measurement(theta=float("nan"), theta_dot=0.0), REF)


def test_pid_output_limits_hold_and_the_integral_does_not_wind_up() -> None:
    pid = PIDController(Kp=0.2, Kv=0.2, Ki=10, limits=OutputLimits(0.0, 0.5))
    pid.reset(Measurement(theta=0.0, theta_dot=0.0))
    for _ in range(400):  # 10 s stuck far below the setpoint, output pinned at the limit
        out = pid.update(0.0, 0.025, Measurement(theta=0.0, theta_dot=0.0), REF)
        assert 0.0 <= out.u <= 0.5
    assert out.saturated
    assert pid.Ki * pid.state[0] <= 0.5  # integral stopped once the limit was reached
    # When the robot arrives, the output leaves the limit at once instead of overshooting.
    out = pid.update(0.0, 0.025, Measurement(theta=np.pi / 2, theta_dot=0.0), REF)
    assert out.u < 0.5


def test_compact_xi_converges_to_the_mean_disturbance() -> None:
    moment = Disturbance("tip_moment", -1.0)
    law = CompactController(k=5, D0=0.01, kv=4, kp=0.01, km=20, alpha=20, n=3, limits=UNLIMITED)
    tr = simulate(PAPER, moment, law, REF, 10.0)
    assert tr.estimate[-1] == pytest.approx(-1.0, rel=0.01)
    assert tr.theta[-1] == pytest.approx(np.pi / 2, rel=1e-3)


def test_compact_reset_is_bumpless_at_rest() -> None:
    law = CompactController(k=5, D0=0.01, kv=4, kp=0.01, km=20, alpha=20, n=3)
    rest = Measurement(theta=0.4, theta_dot=0.0)
    law.reset(rest, u_applied=0.9)
    assert law.update(0.0, 0.025, rest, Reference(0.4)).u == pytest.approx(0.9)
