"""Numbers a reader compares with the paper: overshoot, settling, estimates, curvature."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from labd.model import Chain, Disturbance, attainable_equilibrium
from labd.scenarios._closed_loop import Trajectory


def overshoot_pct(theta: np.ndarray, theta_d: float) -> float:
    """Peak beyond the setpoint, in percent of the setpoint (0 when it never passes it)."""
    if theta_d == 0:
        return math.nan
    peak = float(np.max(theta)) if theta_d > 0 else float(np.min(theta))
    return max(0.0, (peak - theta_d) / theta_d * 100.0)


def settling_time_s(t: np.ndarray, theta: np.ndarray, theta_d: float, band: float = 0.02) -> float:
    """First time after which theta stays within ``band`` of ``theta_d`` (nan if it never does)."""
    outside = np.abs(theta - theta_d) > band * abs(theta_d)
    if outside[-1]:
        return math.nan
    if not outside.any():
        return float(t[0])
    last = int(np.nonzero(outside)[0][-1])
    return float(t[last + 1])


def curvature_deviation(q: np.ndarray) -> np.ndarray:
    """Per sample, how far the joint angles are from constant curvature: ``max |q_i - mean q|``."""
    return np.asarray(np.max(np.abs(q - q.mean(axis=1, keepdims=True)), axis=1))


#: The numbers a ``[[paper]]`` claim may name: ``summarise``'s, and one that compares two runs.
SUMMARY_QUANTITIES: frozenset[str] = frozenset({
    "theta_d_rad", "overshoot_pct", "settling_time_s", "final_theta_rad", "final_error_pct",
    "estimate_final", "disturbance_d0", "max_cc_deviation_rad", "final_cc_deviation_rad",
    "solver_wall_s", "solver_load_s", "rhs_evaluations", "equilibrium_21_error_rad",
    "max_theta_difference_rad",
})


def summarise(
    trajectory: Trajectory, theta_d: float, chain: Chain, disturbance: Disturbance
) -> dict[str, Any]:
    """The ``summary.json`` of a run."""
    final_theta = float(trajectory.theta[-1])
    deviation = curvature_deviation(trajectory.q)
    summary: dict[str, Any] = {
        "theta_d_rad": theta_d,
        "overshoot_pct": overshoot_pct(trajectory.theta, theta_d),
        "settling_time_s": settling_time_s(trajectory.t, trajectory.theta, theta_d),
        "final_theta_rad": final_theta,
        "final_error_pct": abs(final_theta - theta_d) / abs(theta_d) * 100 if theta_d else math.nan,
        "estimate_final": float(trajectory.estimate[-1]),
        "disturbance_d0": disturbance.d0,
        "max_cc_deviation_rad": float(deviation.max()),
        "final_cc_deviation_rad": float(deviation[-1]),
        "final_q_rad": [float(x) for x in trajectory.q[-1]],
        "solver_wall_s": trajectory.solver_wall_s,
        "solver_load_s": trajectory.solver_load_s,
        "rhs_evaluations": trajectory.rhs_evaluations,
    }
    if disturbance.kind != "none":
        try:
            expected = attainable_equilibrium(chain, final_theta, disturbance.d0, disturbance)
            error = float(np.max(np.abs(trajectory.q[-1] - expected.q)))
        except ValueError:  # no equilibrium with that tip angle (a diverged run's last sample)
            error = math.nan
        summary["equilibrium_21_error_rad"] = error
    summary["status"] = trajectory.status
    if trajectory.status == "diverged":
        summary["diverged_at_s"] = trajectory.stopped_at_s
        summary["diverged_reason"] = trajectory.stop_reason
    elif trajectory.status == "solver_failed":  # the state was in range: no divergence
        summary["solver_failed_at_s"] = trajectory.stopped_at_s
        summary["solver_failure"] = trajectory.stop_reason
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in summary.items()}
