"""Closed-loop simulation: plant (2) with a control law, continuous or sampled.

Continuous mode integrates the law's state together with the plant, as the paper's ode23
simulations do with full-state feedback. Sampled mode calls ``Controller.update`` once per
period and holds ``u`` in between, as the daemon's loop does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.integrate import solve_ivp

from labd.control import Controller, ControlOutput
from labd.core import Measurement, Reference
from labd.model import Chain, Disturbance, Matrix, Vector, mass_matrix, velocity_quadratic
from labd.plant import Plant, StateRate, StiffRate, ros2_step

SolverName = Literal["ros2", "rk23", "radau"]


@dataclass
class Trajectory:
    """Samples of one run; arrays of shape (samples,) or (samples, n) for ``q``."""

    t: Vector
    theta: Vector
    theta_dot: Vector
    u: Vector
    estimate: Vector
    q: Matrix
    terms: dict[str, Vector] = field(default_factory=dict)
    solver_wall_s: float = 0.0
    rhs_evaluations: int = 0


@dataclass
class _Recorder:
    t: list[float] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    theta_dot: list[float] = field(default_factory=list)
    u: list[float] = field(default_factory=list)
    estimate: list[float] = field(default_factory=list)
    q: list[Vector] = field(default_factory=list)
    terms: dict[str, list[float]] = field(default_factory=dict)

    def add(self, t: float, m: Measurement, out: ControlOutput) -> None:
        assert m.q is not None
        self.t.append(t)
        self.theta.append(m.theta)
        self.theta_dot.append(m.theta_dot)
        self.u.append(out.u)
        self.estimate.append(math.nan if out.estimate is None else out.estimate)
        self.q.append(m.q.copy())
        for name, value in out.terms.items():
            self.terms.setdefault(name, []).append(value)

    def finish(self, wall_s: float, rhs_evaluations: int) -> Trajectory:
        return Trajectory(
            t=np.array(self.t),
            theta=np.array(self.theta),
            theta_dot=np.array(self.theta_dot),
            u=np.array(self.u),
            estimate=np.array(self.estimate),
            q=np.array(self.q),
            terms={k: np.array(v) for k, v in self.terms.items()},
            solver_wall_s=wall_s,
            rhs_evaluations=rhs_evaluations,
        )


def _measure(chain: Chain, q: Vector, p: Vector) -> tuple[Measurement, Vector, Matrix]:
    M = mass_matrix(chain, q)
    qdot: Vector = np.linalg.solve(M, p).astype(np.float64)
    m = Measurement(theta=float(q.sum()), theta_dot=float(qdot.sum()), q=q, p=p)
    return m, qdot, M


def simulate(
    plant_chain: Chain,
    disturbance: Disturbance,
    controller: Controller,
    reference: Reference,
    duration_s: float,
    *,
    sample_period_s: float = 0.01,
    solver: SolverName = "ros2",
    max_step_s: float = 2.5e-3,
    control_rate_hz: float | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    q0: Vector | None = None,
) -> Trajectory:
    """Run from rest at ``q0`` (default 0) for ``duration_s`` and sample every ``sample_period_s``.

    ``control_rate_hz = None`` integrates the law continuously; a rate samples it with
    zero-order hold (``sample_period_s`` is then the control period).
    """
    if control_rate_hz is not None:
        return _simulate_sampled(
            plant_chain, disturbance, controller, reference, duration_s,
            1.0 / control_rate_hz, max_step_s,
        )
    n = plant_chain.n
    q0 = np.zeros(n) if q0 is None else np.asarray(q0, dtype=np.float64)
    p0 = np.zeros(n)
    m0, _, _ = _measure(plant_chain, q0, p0)
    controller.reset(m0)
    x0 = controller.state.copy()
    size = x0.size
    evaluations = 0

    du_dtheta, du_dthetadot = controller.feedback_slopes()
    ones, eye = np.ones((n, n)), np.eye(n)
    K_open, D_open = plant_chain.stiffness * eye, plant_chain.damping * eye
    # Under feedback the loop's own stiffness and damping join the plant's; at a limit they don't.
    K_closed, D_closed = K_open - du_dtheta * ones, D_open - du_dthetadot * ones

    def closed_loop(t: float, y: Vector) -> StiffRate:
        nonlocal evaluations
        evaluations += 1
        q, p, x = y[:n], y[n : 2 * n], y[2 * n :]
        m, qdot, M = _measure(plant_chain, q, p)
        out = controller.output(x, m, reference)
        dH_dq = -velocity_quadratic(plant_chain, q, qdot) + plant_chain.stiffness * q
        pdot = -dH_dq - plant_chain.damping * qdot + out.u - disturbance.vector(plant_chain, q, t)
        xdot = controller.state_rate(x, m, reference, out.u)
        if out.saturated:
            return StiffRate(np.concatenate([qdot, pdot, xdot]), M, K_open, D_open)
        return StiffRate(np.concatenate([qdot, pdot, xdot]), M, K_closed, D_closed)

    grid = _time_grid(duration_s, sample_period_s, disturbance)
    recorder = _Recorder()
    y = np.concatenate([q0, p0, x0])
    started = time.perf_counter()
    for i, t in enumerate(grid):
        q, p, x = y[:n], y[n : 2 * n], y[2 * n :]
        m, _, _ = _measure(plant_chain, q, p)
        if not math.isclose(t, disturbance.onset_s) or t == 0.0:
            recorder.add(t, m, controller.output(x, m, reference))
        if i + 1 == len(grid):
            break
        t_next = grid[i + 1]
        if solver == "ros2":
            steps = max(1, math.ceil((t_next - t) / max_step_s - 1e-9))
            h = (t_next - t) / steps
            for j in range(steps):
                y = ros2_step(closed_loop, y, t + j * h, h, n)
        else:
            y = _scipy_interval(closed_loop, y, t, t_next, solver, disturbance, rtol, atol)
    wall = time.perf_counter() - started
    controller.state = y[2 * n : 2 * n + size].copy()
    return recorder.finish(wall, evaluations)


def _time_grid(duration_s: float, period_s: float, disturbance: Disturbance) -> list[float]:
    count = round(duration_s / period_s)
    grid = [i * period_s for i in range(count + 1)]
    onset = disturbance.onset_s
    if disturbance.kind != "none" and 0.0 < onset < duration_s and not any(
        math.isclose(onset, g) for g in grid
    ):
        grid.append(onset)
        grid.sort()
    return grid


def _scipy_interval(
    closed_loop: StateRate,
    y: Vector,
    t0: float,
    t1: float,
    solver: SolverName,
    disturbance: Disturbance,
    rtol: float,
    atol: float,
) -> Vector:
    solution = solve_ivp(
        lambda t, yy: closed_loop(t, yy).ydot,
        (t0, t1),
        y,
        method="RK23" if solver == "rk23" else "Radau",
        rtol=rtol,
        atol=atol,
    )
    if not solution.success:
        raise RuntimeError(f"{solver} failed: {solution.message}")
    return np.asarray(solution.y[:, -1], dtype=np.float64)


def _simulate_sampled(
    plant_chain: Chain,
    disturbance: Disturbance,
    controller: Controller,
    reference: Reference,
    duration_s: float,
    period_s: float,
    max_step_s: float,
) -> Trajectory:
    plant = Plant(plant_chain, disturbance, max_step_s=max_step_s)
    controller.reset(plant.measurement())
    recorder = _Recorder()
    started = time.perf_counter()
    for _ in range(round(duration_s / period_s)):
        m = plant.measurement()
        out = controller.update(plant.t, period_s, m, reference)
        recorder.add(plant.t, m, out)
        plant.step(out.u, period_s)
    return recorder.finish(time.perf_counter() - started, plant.rhs_evaluations)
