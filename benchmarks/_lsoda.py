"""The benchmarks' independent reference: a scenario's PID loop by plain solve_ivp(LSODA).

Written from the equations (the chain's (2), the PID with its input limits and conditional
integration), sharing only the model's mass matrix and velocity terms with labd's solvers.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

from labd.model import mass_matrix, velocity_quadratic
from labd.scenarios import Scenario


def pid_theta_lsoda(scenario: Scenario, rtol: float = 1e-6,
                    atol: float = 1e-9) -> tuple[np.ndarray, float]:
    """theta on the scenario's sample grid, and the solve's wall time [s]."""
    chain = scenario.plant.chain()
    disturbance = scenario.disturbance.disturbance()
    c = scenario.controller
    if c.kind != "pid" or c.Kp is None or c.Kv is None or c.Ki is None:
        raise ValueError("the LSODA reference is written for the PID")
    Kp, Kv, Ki = float(c.Kp), float(c.Kv), float(c.Ki)
    lower, upper = c.u_min, c.u_max
    theta_d, n = scenario.setpoint.theta, chain.n

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        q, p, integral = y[:n], y[n : 2 * n], y[2 * n]
        qdot = np.linalg.solve(mass_matrix(chain, q), p)
        error = theta_d - q.sum()
        unlimited = Kp * error - Kv * qdot.sum() + Ki * integral
        u = min(max(unlimited, lower), upper)
        winding_up = (u >= upper and error > 0) or (u <= lower and error < 0)
        pdot = (velocity_quadratic(chain, q, qdot) - chain.stiffness * q
                - chain.damping * qdot + u - disturbance.vector(chain, q, t))
        return np.concatenate([qdot, pdot, [0.0 if (unlimited != u and winding_up) else error]])

    grid = np.linspace(0.0, scenario.duration_s,
                       round(scenario.duration_s / scenario.sample_period_s) + 1)
    started = time.perf_counter()
    solution = solve_ivp(rhs, (0.0, scenario.duration_s), np.zeros(2 * n + 1), method="LSODA",
                         t_eval=grid, rtol=rtol, atol=atol)
    wall = time.perf_counter() - started
    if not solution.success:
        raise RuntimeError(solution.message)
    return np.asarray(solution.y[:n].sum(axis=0)), wall
