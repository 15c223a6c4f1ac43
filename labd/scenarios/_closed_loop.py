"""Closed-loop simulation: plant (2) with a control law, continuous or sampled.

Continuous mode integrates the law's state together with the plant, as the paper's ode23
simulations do with full-state feedback. Sampled mode calls ``Controller.update`` once per
period and holds ``u`` in between, as the daemon's loop does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.integrate import solve_ivp

from labd.control import Controller, ControlOutput, PIDController
from labd.core import Measurement, Reference
from labd.model import Chain, Disturbance, Matrix, Vector, mass_matrix, velocity_quadratic
from labd.plant import Plant, StateRate, StiffRate, kernel, ros2_step
from labd.scenarios._compiled_loop import KernelProblem, kernel_parameters
from labd.scenarios._pid_modes import PIDModes, SolverFailure

SolverName = Literal["rodas3", "ros2", "rk23", "radau"]
Status = Literal["ok", "diverged", "solver_failed"]
#: The default: labd's compiled, error-controlled Rodas3 (labd.plant.kernel).
DEFAULT_SOLVER: SolverName = "rodas3"
#: Longest step the default solver takes [s]; samples in between come from its interpolant.
RODAS3_MAX_STEP_S = 0.1
#: Steps (accepted and rejected) after which Rodas3 hands the rest of the run to Radau.
RODAS3_MAX_STEPS = 200_000
#: Right-hand sides Radau may spend finishing a run Rodas3 stalled on.
RADAU_FALLBACK_EVALUATIONS = 300_000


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
    #: One-off cost of compiling or loading the compiled solver in this process [s].
    solver_load_s: float = 0.0
    #: ``"ok"``; ``"diverged"`` when the state left the physical range; ``"solver_failed"``
    #: when the solver gave up on a state still in range. The samples end where it stopped.
    status: Status = "ok"
    #: Where and why a run that is not ``"ok"`` stopped [s].
    stopped_at_s: float | None = None
    stop_reason: str = ""

    @property
    def diverged_at_s(self) -> float | None:
        """When the state left the physical range (None unless ``status == "diverged"``)."""
        return self.stopped_at_s if self.status == "diverged" else None

    @property
    def diverged_reason(self) -> str:
        """How the state left the physical range ("" unless ``status == "diverged"``)."""
        return self.stop_reason if self.status == "diverged" else ""


@dataclass(frozen=True)
class _Stop:
    """Why a run ended early: ``"diverged"`` or ``"solver_failed"``, when, and the reason."""

    status: Status
    t: float
    reason: str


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

    def finish(self, wall_s: float, rhs_evaluations: int, stop: _Stop | None = None) -> Trajectory:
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
            status="ok" if stop is None else stop.status,
            stopped_at_s=None if stop is None else stop.t,
            stop_reason="" if stop is None else stop.reason,
        )


#: A joint bent further than this is a model pushed past its range, not a manipulator [rad].
MAX_JOINT_RAD = 2 * math.pi
#: The tip may leave [-pi, pi] for at most this long before the run counts as diverged [s].
THETA_GRACE_S = 0.1


class RangeWatch:
    """Decides when a simulated state has left the physical range (then the run stops).

    Non-finite numbers or a joint past 2 pi end the run at once; ``|theta| > pi`` only once it
    has lasted ``THETA_GRACE_S`` (a fast transient may swing past it and come back).
    """

    def __init__(self, theta_limit_rad: float = math.pi) -> None:
        self.theta_limit_rad = theta_limit_rad
        self._theta_out_since: float | None = None

    def check(self, t: float, y: Vector, n: int) -> str | None:
        """A reason if the state ``y = [q, p, x...]`` at ``t`` is out of range, else None."""
        if not bool(np.all(np.isfinite(y))):
            return "the state is no longer finite"
        q = y[:n]
        worst = float(np.max(np.abs(q)))
        if worst > MAX_JOINT_RAD:
            return f"a joint reached {worst:.3g} rad, past 2 pi"
        theta = float(q.sum())
        if abs(theta) <= self.theta_limit_rad:
            self._theta_out_since = None
            return None
        if self._theta_out_since is None:
            self._theta_out_since = t
        if t - self._theta_out_since >= THETA_GRACE_S:
            return (f"theta stayed beyond {self.theta_limit_rad:.4g} rad for {THETA_GRACE_S:g} s "
                    f"(theta = {theta:.3g})")
        return None


def _solver_stop(watch: RangeWatch, solver: str, t: float, y: Vector, n: int,
                 problem: str) -> _Stop:
    """A solver that gave up at ``(t, y)``: a divergence only if that state is out of range.

    A stiff or chattering loop can make a solver fail on a state that is still physical;
    calling that "diverged" would blame the robot for the solver.
    """
    out_of_range = watch.check(t, y, n)
    if out_of_range is not None:
        return _Stop("diverged", t, f"{out_of_range} (and the {solver} solver failed: {problem})")
    return _Stop("solver_failed", t, f"the {solver} solver failed with the state still in "
                 f"range: {problem}")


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
    solver: SolverName = DEFAULT_SOLVER,
    max_step_s: float = 2.5e-3,
    control_rate_hz: float | None = None,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    q0: Vector | None = None,
    theta_limit_rad: float = math.pi,
) -> Trajectory:
    """Run from rest at ``q0`` (default 0) for ``duration_s`` and sample every ``sample_period_s``.

    ``control_rate_hz = None`` integrates the law continuously; a rate samples it with
    zero-order hold (``sample_period_s`` is then the control period). The default solver is
    ``"rodas3"`` with ``rtol``/``atol``; ``max_step_s`` is ROS2's (and the sampled plant's)
    fixed step; ``"radau"`` and ``"rk23"`` are scipy's on the Python law (a PID's
    anti-windup in modes, as the default solver has it). A run that leaves the physical
    range, or whose solver gives up, stops there (``Trajectory.status``).
    """
    if control_rate_hz is not None:
        return _simulate_sampled(
            plant_chain, disturbance, controller, reference, duration_s,
            1.0 / control_rate_hz, max_step_s, theta_limit_rad,
        )
    n = plant_chain.n
    q0 = np.zeros(n) if q0 is None else np.asarray(q0, dtype=np.float64)
    p0 = np.zeros(n)
    m0, _, _ = _measure(plant_chain, q0, p0)
    controller.reset(m0)
    x0 = controller.state.copy()
    grid = _time_grid(duration_s, sample_period_s, disturbance)
    y = np.concatenate([q0, p0, x0])
    prefix: Trajectory | None = None
    if solver == "rodas3":
        problem = kernel_parameters(plant_chain, disturbance, controller, reference)
        if problem is None:
            solver = "radau"  # a law the kernel does not know: integrate the Python law
        else:
            prefix, y_last = _simulate_compiled(
                problem, controller, y, grid, rtol, atol, theta_limit_rad)
            if prefix.stop_reason != _STALLED:
                return prefix
            # Stalled (none of the property tests' cases does; the PID sliding along a limit
            # is a mode of the kernel's own). Radau on the Python law finishes from the last
            # sample, within a budget of its own (a loop too stiff for both, like Kp = 1e12,
            # ends as a solver failure).
            grid, y, solver = grid[prefix.t.size - 1 :], y_last, "radau"
    size = x0.size
    evaluations = 0

    du_dtheta, du_dthetadot = controller.feedback_slopes()
    ones, eye = np.ones((n, n)), np.eye(n)
    K_open, D_open = plant_chain.stiffness * eye, plant_chain.damping * eye
    # Under feedback the loop's own stiffness and damping join the plant's; at a limit they don't.
    K_closed, D_closed = K_open - du_dtheta * ones, D_open - du_dthetadot * ones

    budget = RADAU_FALLBACK_EVALUATIONS if prefix is not None else math.inf

    def count() -> None:
        nonlocal evaluations
        evaluations += 1
        if evaluations > budget:
            raise RuntimeError(f"more than {RADAU_FALLBACK_EVALUATIONS} right-hand sides")

    # The PID's anti-windup switch in scipy's solvers: in modes with located switches, as the
    # kernel does (a solver that follows the state's side chatters where the loop slides).
    modes = None
    if solver in ("radau", "rk23") and type(controller) is PIDController:
        modes = PIDModes(plant_chain, disturbance, controller, reference,
                         "RK23" if solver == "rk23" else "Radau", rtol, atol, count)

    def closed_loop(t: float, y: Vector) -> StiffRate:
        count()
        q, p, x = y[:n], y[n : 2 * n], y[2 * n :]
        m, qdot, M = _measure(plant_chain, q, p)
        out = controller.output(x, m, reference)
        dH_dq = -velocity_quadratic(plant_chain, q, qdot) + plant_chain.stiffness * q
        pdot = -dH_dq - plant_chain.damping * qdot + out.u - disturbance.vector(plant_chain, q, t)
        xdot = controller.state_rate(x, m, reference, out.u)
        if out.saturated:
            return StiffRate(np.concatenate([qdot, pdot, xdot]), M, K_open, D_open)
        return StiffRate(np.concatenate([qdot, pdot, xdot]), M, K_closed, D_closed)

    recorder = _Recorder()
    watch = RangeWatch(theta_limit_rad)
    stop: _Stop | None = None
    started = time.perf_counter()
    with np.errstate(all="ignore"):  # divergence is detected from the state, not warned about
        for i, t in enumerate(grid):
            reason = watch.check(t, y, n)
            if reason is not None:
                stop = _Stop("diverged", t, reason)
                break
            q, p, x = y[:n], y[n : 2 * n], y[2 * n :]
            m, _, _ = _measure(plant_chain, q, p)
            out = controller.output(x, m, reference)
            if modes is not None and modes.mode is not None and modes.mode.side != 0:
                out = replace(out, u=modes.limit(modes.mode.side))  # held there, not rounded
            recorder.add(t, m, out)
            if i + 1 == len(grid):
                break
            t_next = grid[i + 1]
            try:
                if solver == "ros2":
                    steps = max(1, math.ceil((t_next - t) / max_step_s - 1e-9))
                    h = (t_next - t) / steps
                    for j in range(steps):
                        y = ros2_step(closed_loop, y, t + j * h, h, n)
                elif modes is not None:
                    y = modes.advance(y, t, t_next)
                else:
                    y = _scipy_interval(closed_loop, y, t, t_next, solver, disturbance, rtol, atol)
            except SolverFailure as exc:
                stop = _solver_stop(watch, solver, exc.t, exc.y, n, str(exc))
                break
            except (ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
                # Raised inside a step: the last state known is the interval's start.
                stop = _solver_stop(watch, solver, t, y, n, str(exc))
                break
    wall = time.perf_counter() - started
    controller.state = y[2 * n : 2 * n + size].copy()
    rest = recorder.finish(wall, evaluations, stop)
    return rest if prefix is None else _joined(prefix, rest)


def _joined(head: Trajectory, tail: Trajectory) -> Trajectory:
    """``head`` up to (not including) its last sample, where ``tail`` starts, then ``tail``."""
    def cat(a: Vector, b: Vector) -> Vector:
        return np.concatenate([a[:-1], b]) if b.size else a

    return Trajectory(
        t=cat(head.t, tail.t), theta=cat(head.theta, tail.theta),
        theta_dot=cat(head.theta_dot, tail.theta_dot), u=cat(head.u, tail.u),
        estimate=cat(head.estimate, tail.estimate),
        q=np.concatenate([head.q[:-1], tail.q]) if tail.t.size else head.q,
        terms={k: cat(v, tail.terms.get(k, np.zeros(0))) for k, v in head.terms.items()},
        solver_wall_s=head.solver_wall_s + tail.solver_wall_s,
        rhs_evaluations=head.rhs_evaluations + tail.rhs_evaluations,
        solver_load_s=head.solver_load_s, status=tail.status,
        stopped_at_s=tail.stopped_at_s, stop_reason=tail.stop_reason,
    )


#: The kernel's stops: the state out of range, or the solver giving up (at the last sample
#: the state was in range, so that is no divergence).
_STATUS_REASONS: dict[int, tuple[Status, str]] = {
    kernel.STATUS_NOT_FINITE: ("diverged", "the state is no longer finite"),
    kernel.STATUS_JOINT: ("diverged", "a joint passed 2 pi"),
    kernel.STATUS_STEPS: ("solver_failed",
                          f"the rodas3 solver needed more than {RODAS3_MAX_STEPS} steps"),
    kernel.STATUS_STEP_SIZE: ("solver_failed", "the rodas3 solver's step fell below 1e-13 s "
                              "with the state still in range"),
}


_STALLED = _STATUS_REASONS[kernel.STATUS_STEPS][1]
_kernel_loaded = False


def _load_kernel() -> float:
    """Compile (first time after a clone) or load the kernel; seconds it took, 0 once loaded.

    ``solver_wall_s`` then measures the integration alone; the one-off cost is reported
    apart as ``solver_load_s``.
    """
    global _kernel_loaded
    if _kernel_loaded:
        return 0.0
    started = time.perf_counter()
    kernel.warm()
    _kernel_loaded = True
    return time.perf_counter() - started


def _simulate_compiled(
    problem: KernelProblem,
    controller: Controller,
    y0: Vector,
    grid: list[float],
    rtol: float,
    atol: float,
    theta_limit_rad: float,
) -> tuple[Trajectory, Vector]:
    """The compiled run, and the full state ``[q, p, x]`` at its last sample."""
    n = int(problem.ipar[kernel.I_N])
    load_s = _load_kernel()
    # atol is in radians; the momenta's share is scaled by the chain's inertia [kg m^2], so a
    # light plant's small p are held as accurately as a heavy one's (p ~ inertia * qdot).
    tolerances = np.full(y0.size, atol)
    tolerances[n : 2 * n] *= problem.inertia
    started = time.perf_counter()
    Y, R, reached, status, t_status, evaluations, _, _, _ = kernel.integrate(
        problem.coupling, problem.lengths, problem.arm, problem.ipar, problem.fpar,
        np.ascontiguousarray(y0, dtype=np.float64), np.asarray(grid, dtype=np.float64),
        rtol, tolerances, RODAS3_MAX_STEP_S, MAX_JOINT_RAD, theta_limit_rad, THETA_GRACE_S,
        RODAS3_MAX_STEPS, kernel.FIRST_STEP_S,
    )
    wall = time.perf_counter() - started
    kept = slice(0, reached + 1)
    Y, R = Y[kept], R[kept]
    names = (("proportional", "derivative", "integral") if controller.kind == "pid"
             else ("u_es", "u_di", "u_tilde"))
    stop = None
    if status != kernel.STATUS_OK:
        kind, reason = _STATUS_REASONS.get(status, (
            "diverged", f"theta stayed beyond {theta_limit_rad:.4g} rad for {THETA_GRACE_S:g} s"))
        stop = _Stop(kind, float(t_status), reason)
    if reached >= 0:
        controller.state = Y[-1, 2 * n :].copy()
    y_last = Y[-1].copy() if reached >= 0 else np.asarray(y0, dtype=np.float64)
    return Trajectory(
        t=np.asarray(grid[: reached + 1], dtype=np.float64),
        theta=Y[:, :n].sum(axis=1),
        theta_dot=R[:, 1].copy(),
        u=R[:, 0].copy(),
        estimate=R[:, 5].copy(),
        q=Y[:, :n].copy(),
        terms={name: R[:, 2 + i].copy() for i, name in enumerate(names)},
        solver_wall_s=wall,
        rhs_evaluations=int(evaluations),
        solver_load_s=load_s,
        status="ok" if stop is None else stop.status,
        stopped_at_s=None if stop is None else stop.t,
        stop_reason="" if stop is None else stop.reason,
    ), y_last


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
    # The grid holds the onset, so no interval straddles it: the disturbance is on or off for
    # the whole interval, decided at its middle (a stage at t1 == onset must not switch it on).
    t_mid = 0.5 * (t0 + t1)
    solution = solve_ivp(
        lambda t, yy: closed_loop(t_mid, yy).ydot,
        (t0, t1),
        y,
        method="RK23" if solver == "rk23" else "Radau",
        rtol=rtol,
        atol=atol,
    )
    if not solution.success:
        raise SolverFailure(f"{solver} failed: {solution.message}", float(solution.t[-1]),
                            solution.y[:, -1].copy())
    return np.asarray(solution.y[:, -1], dtype=np.float64)


def _simulate_sampled(
    plant_chain: Chain,
    disturbance: Disturbance,
    controller: Controller,
    reference: Reference,
    duration_s: float,
    period_s: float,
    max_step_s: float,
    theta_limit_rad: float,
) -> Trajectory:
    plant = Plant(plant_chain, disturbance, max_step_s=max_step_s)
    controller.reset(plant.measurement())
    recorder = _Recorder()
    watch = RangeWatch(theta_limit_rad)
    stop: _Stop | None = None
    n = plant_chain.n
    started = time.perf_counter()
    with np.errstate(all="ignore"):
        for _ in range(round(duration_s / period_s) + 1):
            reason = watch.check(plant.t, np.concatenate([plant.q, plant.p]), n)
            if reason is not None:
                stop = _Stop("diverged", plant.t, reason)
                break
            m = plant.measurement()
            try:
                out = controller.update(plant.t, period_s, m, reference)
                recorder.add(plant.t, m, out)
                if plant.t >= duration_s - 0.5 * period_s:
                    break
                plant.step(out.u, period_s)
            except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
                stop = _Stop("diverged", plant.t, f"the sampled loop failed: {exc}")
                break
    return recorder.finish(time.perf_counter() - started, plant.rhs_evaluations, stop)
