"""Many PID variants of one model size integrated together: one vectorised right-hand side.

A scenario run costs about 60 us per right-hand side in numpy calls on 3x3 arrays; the
arrays are so small that the call overhead is everything. Stacking B variants into (B, n)
and (B, n, n) arrays makes one call do B variants' work. Each variant keeps its own step
size and error control (the step is accepted or rejected per variant), so a variant that
needs small steps does not slow the others' accuracy, only the batch's wall time.

The method is the L-stable four-stage Rosenbrock method ROS4 (order 4, embedded order 3;
Hairer and Wanner, Solving ODEs II, Table 7.2, Shampine's coefficients) with the exact
Jacobian approximated by one batched forward difference per step. Samples come from the
cubic Hermite interpolant of each accepted step (fourth-order accurate like the step).
The disturbance switches on at its onset: steps end there and never straddle it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt

from labd.model import Disturbance
from labd.scenarios import Scenario, Trajectory

Array = npt.NDArray[np.float64]

# ROS4 (Shampine's L-stable choice), the KPP formulation: G = I/(h gamma) - J,
# G K_i = f(y + sum_j a_ij K_j) + sum_j c_ij K_j / h; y+ = y + sum m_i K_i; err = sum e_i K_i.
_GAMMA = 0.57282
_A21 = 2.0
_A31, _A32 = 1.867943637803922, 0.2344449711399156
_C21 = -7.137615036412310
_C31, _C32 = 2.580708087951457, 0.6515950076447975
_C41, _C42, _C43 = -2.137148994382534, -0.3214669691237626, -0.6949742501781779
_M = (2.255570073418735, 0.2870493262186792, 0.4353179431840180, 1.093502252409163)
_E = (-0.2815431932141155, -0.07276199124938920, -0.1082196201495311, -1.093502252409163)
_ORDER = 4.0

#: Joint angles beyond this [rad] (16 turns) mean the closed loop has run away.
DIVERGENCE_BOUND_RAD = 100.0


def batchable(scenario: Scenario) -> bool:
    """Whether ``integrate_pid_batch`` can run this scenario (continuous PID)."""
    return scenario.controller.kind == "pid" and scenario.control_rate_hz is None


def batch_key(scenario: Scenario) -> tuple[object, ...]:
    """Variants with equal keys share array shapes and equations, so they batch together."""
    return (scenario.plant.n, scenario.disturbance.kind, scenario.duration_s,
            scenario.sample_period_s)


@dataclass
class BatchOutcome:
    """One variant's result: a trajectory, or why it has none."""

    trajectory: Trajectory | None
    diverged_at_s: float | None = None
    steps: int = 0
    rejected: int = 0


@dataclass
class _Parameters:
    """Per-variant constants, stacked along the first axis."""

    coupling: Array  # (B, n, n): c_ij of the chain
    lengths: Array  # (B, n)
    moment_arm: Array  # (B, n): sum_k m_k a[k, j], for gravity
    k: Array
    damping: Array
    d0: Array
    Kp: Array
    Kv: Array
    Ki: Array
    lower: Array
    upper: Array
    theta_d: Array
    kind: str = "none"

    def take(self, index: npt.NDArray[np.intp]) -> _Parameters:
        fields = {name: getattr(self, name)[index] for name in (
            "coupling", "lengths", "moment_arm", "k", "damping", "d0", "Kp", "Kv", "Ki",
            "lower", "upper", "theta_d")}
        return _Parameters(kind=self.kind, **fields)


class _Shapes:
    """Constant matrices of one model size: T (phi = T q) and kron(T, T) for M = T^T m T."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.T = np.tril(np.ones((n, n)))
        self.T_t = np.ascontiguousarray(self.T.T)
        self.kron = np.kron(self.T, self.T)
        self.eye = np.eye(n)
        self.ones = np.ones((n, n))


def _spd_solve(M: Array, b: Array) -> Array:
    """``M x = b`` for stacked symmetric positive definite ``M`` (Cholesky, loops over n).

    For 3x3 matrices LAPACK's per-matrix overhead is most of ``np.linalg.solve``'s time.
    """
    n = M.shape[1]
    L = np.zeros_like(M)
    for j in range(n):
        row = L[:, j, :j]
        L[:, j, j] = np.sqrt(M[:, j, j] - np.einsum("bk,bk->b", row, row))
        if j + 1 < n:
            L[:, j + 1 :, j] = (M[:, j + 1 :, j] - np.einsum("bik,bk->bi", L[:, j + 1 :, :j], row)
                                ) / L[:, j, j][:, None]
    z = np.empty_like(b)
    for i in range(n):
        z[:, i] = (b[:, i] - np.einsum("bk,bk->b", L[:, i, :i], z[:, :i])) / L[:, i, i]
    x = np.empty_like(b)
    for i in reversed(range(n)):
        x[:, i] = (z[:, i] - np.einsum("bk,bk->b", L[:, i + 1 :, i], x[:, i + 1 :])) / L[:, i, i]
    return x


@dataclass
class _Rates:
    """``ydot`` and what the Jacobian's analytic blocks need."""

    ydot: Array
    u: Array
    theta_dot: Array
    M: Array
    qdot_slope: Array  # Q = d pdot / d qdot, (B, n, n)
    integral_slope: Array  # d pdot_i / d x (the same for every i)
    integrating: Array  # 1 where x' = theta_d - theta, 0 while anti-windup freezes it

    def take(self, index: npt.NDArray[np.intp]) -> _Rates:
        return _Rates(*(getattr(self, f.name)[index] for f in fields(self)))

    def put(self, index: npt.NDArray[np.intp], other: _Rates) -> None:
        for f in fields(self):
            getattr(self, f.name)[index] = getattr(other, f.name)


def _rates(sh: _Shapes, par: _Parameters, y: Array, disturbed: Array,
           slopes: bool = False) -> _Rates:
    """``ydot`` for stacked states ``y = [q, p, x]`` (B, 2n + 1)."""
    n, B = sh.n, y.shape[0]
    q, p, x = y[:, :n], y[:, n : 2 * n], y[:, 2 * n]
    phi = q @ sh.T_t
    difference = phi[:, :, None] - phi[:, None, :]
    m_phi = par.coupling * np.cos(difference)
    M = (m_phi.reshape(B, n * n) @ sh.kron).reshape(B, n, n)
    qdot = _spd_solve(M, p)
    theta, theta_dot = q.sum(axis=1), qdot.sum(axis=1)
    error = par.theta_d - theta
    unlimited = par.Kp * error - par.Kv * theta_dot + par.Ki * x
    u = np.minimum(np.maximum(unlimited, par.lower), par.upper)
    w = qdot @ sh.T_t
    s = par.coupling * np.sin(difference)
    s_w = (s @ w[:, :, None])[:, :, 0]
    pdot = -((w * s_w) @ sh.T) - par.k[:, None] * q - par.damping[:, None] * qdot + u[:, None]
    if par.kind == "tip_moment":
        pdot -= (par.d0 * disturbed)[:, None]
    elif par.kind == "tip_force":
        pdot -= (par.d0 * disturbed)[:, None] * ((par.lengths * np.sin(phi)) @ sh.T)
    elif par.kind == "gravity":
        pdot -= (par.d0 * disturbed)[:, None] * ((par.moment_arm * np.cos(phi)) @ sh.T)
    winding_up = ((u >= par.upper) & (error > 0)) | ((u <= par.lower) & (error < 0))
    frozen = (unlimited != u) & winding_up
    xdot = np.where(frozen, 0.0, error)
    ydot = np.concatenate([qdot, pdot, xdot[:, None]], axis=1)
    if not slopes:
        return _Rates(ydot, u, theta_dot, M, M, u, u)
    free = (unlimited == u).astype(np.float64)
    # d(quadratic)/d qdot = -T^T (diag(S w) + diag(w) S) T
    inner = s * w[:, :, None] + s_w[:, :, None] * sh.eye
    quad_slope = -(sh.T_t @ inner @ sh.T)
    Q = (quad_slope - par.damping[:, None, None] * sh.eye
         - (par.Kv * free)[:, None, None] * sh.ones)
    return _Rates(ydot, u, theta_dot, M, Q, par.Ki * free, (~frozen).astype(np.float64))


def _outputs(sh: _Shapes, par: _Parameters, y: Array) -> tuple[Array, Array]:
    """``u`` and ``theta_dot`` at stacked states: the part of ``_rates`` the samples need."""
    n, B = sh.n, y.shape[0]
    q, p, x = y[:, :n], y[:, n : 2 * n], y[:, 2 * n]
    phi = q @ sh.T_t
    m_phi = par.coupling * np.cos(phi[:, :, None] - phi[:, None, :])
    M = (m_phi.reshape(B, n * n) @ sh.kron).reshape(B, n, n)
    theta_dot = _spd_solve(M, p).sum(axis=1)
    unlimited = par.Kp * (par.theta_d - q.sum(axis=1)) - par.Kv * theta_dot + par.Ki * x
    return np.minimum(np.maximum(unlimited, par.lower), par.upper), theta_dot


def _q_jacobian(sh: _Shapes, par_rep: _Parameters, y: Array, f0: Array,
                disturbed_rep: Array) -> Array:
    """d(qdot, pdot)/dq by forward differences, every variant and column in one evaluation."""
    B, N = y.shape
    n = sh.n
    step = 1.5e-8 * np.maximum(np.abs(y[:, :n]), 1e-3)  # sqrt(eps) relative, floored
    shifted = np.repeat(y[:, None, :], n, axis=1)
    shifted[:, np.arange(n), np.arange(n)] += step
    f = _rates(sh, par_rep, shifted.reshape(B * n, N), disturbed_rep).ydot.reshape(B, n, N)
    # f[b, j, :] is f at y + step_j e_j: column j of the Jacobian.
    return np.asarray(np.swapaxes((f[:, :, : 2 * n] - f0[:, None, : 2 * n])
                                  / step[:, :, None], 1, 2))


class _StageSolver:
    """Solves ``(I/(h gamma) - J) k = r`` by eliminating p and x: one n x n system per variant.

    With ``J = [[Jqq, M^-1, 0], [Jpq, Q M^-1, g 1], [-w 1^T, 0, 0]]`` and ``c = 1/(h gamma)``:
    ``S k_q = r_p + (cM - Q) r_q + g r_x / c``, ``S = -Jpq + (cM - Q)(cI - Jqq) + (w g/c) 1 1^T``;
    then ``k_p = M ((cI - Jqq) k_q - r_q)`` and ``k_x = (r_x - w 1^T k_q) / c``.
    """

    def __init__(self, sh: _Shapes, c: Array, jac_q: Array, rates: _Rates) -> None:
        n = sh.n
        self.n, self.c = n, c
        c3 = c[:, None, None]
        self.Jqq, Jpq = jac_q[:, :n, :], jac_q[:, n:, :]
        self.M = rates.M
        self.cM_Q = c3 * rates.M - rates.qdot_slope
        self.cI_Jqq = c3 * sh.eye - self.Jqq
        self.g = rates.integral_slope
        self.w = rates.integrating
        self.S = (-Jpq + self.cM_Q @ self.cI_Jqq
                  + (self.w * self.g / c)[:, None, None] * sh.ones)

    def __call__(self, r: Array) -> Array:
        n, c = self.n, self.c
        rq, rp, rx = r[:, :n], r[:, n : 2 * n], r[:, 2 * n]
        rhs = rp + (self.cM_Q @ rq[:, :, None])[:, :, 0] + (self.g * rx / c)[:, None]
        kq = np.linalg.solve(self.S, rhs[:, :, None])[:, :, 0]
        z = (self.cI_Jqq @ kq[:, :, None])[:, :, 0] - rq
        kp = (self.M @ z[:, :, None])[:, :, 0]
        kx = (rx - self.w * kq.sum(axis=1)) / c
        return np.concatenate([kq, kp, kx[:, None]], axis=1)


def _parameters(scenarios: list[Scenario]) -> tuple[_Parameters, list[Disturbance]]:
    chains = [s.plant.chain() for s in scenarios]
    disturbances = [s.disturbance.disturbance() for s in scenarios]
    controllers = [s.controller for s in scenarios]
    par = _Parameters(
        coupling=np.stack([c.coupling for c in chains]),
        lengths=np.stack([c.lengths for c in chains]),
        moment_arm=np.stack([c.gravity_arm for c in chains]),
        k=np.array([c.stiffness for c in chains]),
        damping=np.array([c.damping for c in chains]),
        d0=np.array([d.d0 for d in disturbances]),
        Kp=np.array([float(c.Kp or 0.0) for c in controllers]),
        Kv=np.array([float(c.Kv or 0.0) for c in controllers]),
        Ki=np.array([float(c.Ki or 0.0) for c in controllers]),
        lower=np.array([c.u_min for c in controllers]),
        upper=np.array([c.u_max for c in controllers]),
        theta_d=np.array([s.setpoint.theta for s in scenarios]),
        kind=disturbances[0].kind,
    )
    return par, disturbances


def integrate_pid_batch(
    scenarios: list[Scenario], *, rtol: float = 1e-5, atol: float = 1e-8,
    max_step_s: float = 0.2,
) -> list[BatchOutcome]:
    """Simulate PID scenarios that share ``batch_key``, from rest, each with its own steps.

    Returns one outcome per scenario, in order; a variant whose state leaves
    ``DIVERGENCE_BOUND_RAD`` or stops being finite is stopped there (``diverged_at_s``).
    """
    if not scenarios:
        return []
    keys = {batch_key(s) for s in scenarios}
    if len(keys) != 1 or not all(batchable(s) for s in scenarios):
        raise ValueError("a batch needs continuous-PID scenarios with one batch_key")
    started = time.perf_counter()
    par_all, disturbances = _parameters(scenarios)
    B, n = len(scenarios), scenarios[0].plant.n
    sh = _Shapes(n)
    N = 2 * n + 1
    duration, period = scenarios[0].duration_s, scenarios[0].sample_period_s
    onset = np.array([d.onset_s if d.kind != "none" else 0.0 for d in disturbances])
    grids, sizes = _sample_grids(duration, period, disturbances)
    y = np.zeros((B, N))
    t = np.zeros(B)
    h = np.full(B, 1e-4)
    samples = np.full((B, grids.shape[1], N), np.nan)
    samples[:, 0] = y
    next_sample = np.ones(B, dtype=np.intp)
    steps, rejected = np.zeros(B, dtype=np.int64), np.zeros(B, dtype=np.int64)
    diverged_at = np.full(B, np.nan)
    running = np.ones(B, dtype=bool)
    last_rejected = np.zeros(B, dtype=bool)
    history = _History(B, N)
    now = _rates(sh, par_all, y, (t >= onset - 1e-12).astype(np.float64), slopes=True)
    active = np.arange(B)
    par, par_rep = par_all, par_all.take(np.repeat(active, n))
    while active.size:
        ya, ta = y[active], t[active]
        here = now if active.size == B else now.take(active)
        on = (ta >= onset[active] - 1e-12).astype(np.float64)
        stop = np.where(on == 0.0, onset[active], duration)
        ha = np.minimum(h[active], stop - ta)
        jac_q = _q_jacobian(sh, par_rep, ya, here.ydot, np.repeat(on, n))
        solve = _StageSolver(sh, 1.0 / (ha * _GAMMA), jac_q, here)
        inv_h = (1.0 / ha)[:, None]
        K1 = solve(here.ydot)
        F2 = _rates(sh, par, ya + _A21 * K1, on).ydot
        K2 = solve(F2 + _C21 * inv_h * K1)
        F3 = _rates(sh, par, ya + _A31 * K1 + _A32 * K2, on).ydot
        K3 = solve(F3 + inv_h * (_C31 * K1 + _C32 * K2))
        K4 = solve(F3 + inv_h * (_C41 * K1 + _C42 * K2 + _C43 * K3))
        y_new = ya + _M[0] * K1 + _M[1] * K2 + _M[2] * K3 + _M[3] * K4
        err = _E[0] * K1 + _E[1] * K2 + _E[2] * K3 + _E[3] * K4
        scale = atol + rtol * np.maximum(np.abs(ya), np.abs(y_new))
        with np.errstate(over="ignore", invalid="ignore"):
            norm = np.sqrt(np.mean((err / scale) ** 2, axis=1))
        finite = np.isfinite(y_new).all(axis=1) & np.isfinite(norm)
        accept = finite & (norm <= 1.0)
        with np.errstate(divide="ignore", over="ignore"):
            factor = np.clip(0.9 * np.maximum(norm, 1e-10) ** (-1.0 / _ORDER), 0.2, 6.0)
        factor = np.where(finite, factor, 0.2)
        factor = np.where(last_rejected[active] & (factor > 1.0), 1.0, factor)
        steps[active] += 1
        rejected[active[~accept]] += 1
        last_rejected[active] = ~accept
        if accept.any():
            ok, local = active[accept], np.nonzero(accept)[0]
            t_new, y_acc = ta[accept] + ha[accept], y_new[accept]
            # The next step's right-hand side: switched on if this step ended at the onset.
            on_next = (t_new >= onset[ok] - 1e-12).astype(np.float64)
            after = _rates(sh, par.take(local), y_acc, on_next, slopes=True)
            switched = on_next != on[accept]
            _record(samples, next_sample, grids, sizes, ok, ta[accept], t_new, ya[accept],
                    y_acc, history)
            if switched.any():  # the onset: a new transient, and a kink not to interpolate over
                history.forget(ok[switched])
                factor[np.nonzero(accept)[0][switched]] = 1e-4 / ha[accept][switched]
            y[ok], t[ok] = y_acc, t_new
            now.put(ok, after)
        h[active] = np.minimum(ha * factor, max_step_s)
        # Runaway, or a step size that collapsed (every attempt non-finite or rejected).
        blown = (np.abs(y[active, :n]).max(axis=1) > DIVERGENCE_BOUND_RAD) | (
            h[active] < 1e-10 * max(duration, 1.0))
        finished = active[(t[active] >= duration - 1e-12) | blown]
        if blown.any():
            diverged_at[active[blown]] = t[active[blown]]
        if finished.size:
            running[finished] = False
            active = np.nonzero(running)[0]
            par, par_rep = par_all.take(active), par_all.take(np.repeat(active, n))
    wall = time.perf_counter() - started
    outcomes: list[BatchOutcome] = []
    for first in range(0, B, 64):  # the samples' u and theta_dot, 64 variants at a time
        chunk = np.arange(first, min(first + 64, B))
        outcomes += _trajectories(sh, par_all, chunk, grids, sizes, samples, wall / B, steps,
                                  rejected, diverged_at)
    return outcomes


def _sample_grids(duration: float, period: float, disturbances: list[Disturbance]
                  ) -> tuple[Array, npt.NDArray[np.intp]]:
    """Each variant's sample times (rows padded with inf) and how many it has.

    As the scenario runner's: the period's grid, plus a mid-run onset between two samples.
    """
    count = round(duration / period)
    base = np.arange(count + 1) * period
    times = []
    for d in disturbances:
        extra = (d.kind != "none" and 0.0 < d.onset_s < duration
                 and not np.isclose(base, d.onset_s, rtol=1e-9, atol=0.0).any())
        times.append(np.sort(np.append(base, d.onset_s)) if extra else base)
    sizes = np.array([t.size for t in times], dtype=np.intp)
    grids = np.full((len(times), int(sizes.max())), np.inf)
    for row, t in enumerate(times):
        grids[row, : t.size] = t
    return grids, sizes


class _History:
    """The two accepted points before each variant's current step, for the samples' cubic.

    Samples are interpolated through y values only: a Hermite interpolant would use f at
    the step's ends, and on this stiff system f multiplies the (tolerated) error of the fast
    mode by h * 7e4 (its rate, 1/s), which spoils the sampled momenta and the input u.
    """

    def __init__(self, B: int, N: int) -> None:
        self.t = np.zeros((B, 2))
        self.y = np.zeros((B, 2, N))
        self.count = np.zeros(B, dtype=np.intp)

    def forget(self, rows: npt.NDArray[np.intp]) -> None:
        """Start afresh (at a discontinuity such as the onset)."""
        self.count[rows] = 0

    def push(self, rows: npt.NDArray[np.intp], t: Array, y: Array) -> None:
        self.t[rows, 0], self.y[rows, 0] = self.t[rows, 1], self.y[rows, 1]
        self.t[rows, 1], self.y[rows, 1] = t, y
        self.count[rows] = np.minimum(self.count[rows] + 1, 2)


def _lagrange(nodes: Array, values: Array, s: Array) -> Array:
    """Interpolate ``values`` (m, k, N) given at ``nodes`` (m, k) at times ``s`` (m,)."""
    k = nodes.shape[1]
    result = np.zeros((nodes.shape[0], values.shape[2]))
    for i in range(k):
        weight = np.ones(nodes.shape[0])
        for j in range(k):
            if j != i:
                weight *= (s - nodes[:, j]) / (nodes[:, i] - nodes[:, j])
        result += weight[:, None] * values[:, i]
    return result


def _record(
    samples: Array, next_sample: npt.NDArray[np.intp], grids: Array,
    sizes: npt.NDArray[np.intp], rows: npt.NDArray[np.intp], t0: Array, t1: Array, y0: Array,
    y1: Array, history: _History,
) -> None:
    """Fill the grid samples inside each accepted step: a cubic through the last 4 points.

    All the samples due in this step, of every variant, in one pass.
    """
    start = next_sample[rows]
    # Each grid row is sorted (padded with inf): the samples due are those up to t1.
    end = np.minimum((grids[rows] <= (t1 + 1e-12)[:, None]).sum(axis=1), sizes[rows])
    due = np.maximum(end - start, 0)
    if due.any():
        owner = np.repeat(np.arange(rows.size), due)  # which of ``rows`` each sample is of
        index = start[owner] + np.arange(owner.size) - np.repeat(np.cumsum(due) - due, due)
        r = rows[owner]
        s = grids[r, index]
        count = history.count[r]
        value = np.empty((owner.size, y0.shape[1]))
        for known in (0, 1, 2):  # previous points available: linear, quadratic, cubic
            pick = count == known
            if not pick.any():
                continue
            o, rr = owner[pick], r[pick]
            nodes = np.concatenate([history.t[rr, 2 - known :], t0[o, None], t1[o, None]],
                                   axis=1)
            values = np.concatenate([history.y[rr, 2 - known :], y0[o, None], y1[o, None]],
                                    axis=1)
            value[pick] = _lagrange(nodes, values, s[pick])
        samples[r, index] = value
        next_sample[rows] = np.maximum(start, end)
    history.push(rows, t0, y0)


def _trajectories(
    sh: _Shapes, par_all: _Parameters, chunk: npt.NDArray[np.intp], grids: Array,
    sizes: npt.NDArray[np.intp], samples: Array, wall_s: float,
    steps: npt.NDArray[np.int64], rejected: npt.NDArray[np.int64], diverged_at: Array,
) -> list[BatchOutcome]:
    n, S = sh.n, grids.shape[1]
    states = samples[chunk].reshape(chunk.size * S, -1)
    rep = par_all.take(np.repeat(chunk, S))
    with np.errstate(invalid="ignore"):  # diverged variants' samples stop being finite
        u_flat, theta_dot_flat = _outputs(sh, rep, np.nan_to_num(states))
    u, theta_dot = u_flat.reshape(chunk.size, S), theta_dot_flat.reshape(chunk.size, S)
    q_all = samples[chunk, :, :n]
    integral_all = (rep.Ki * states[:, 2 * n]).reshape(chunk.size, S)
    outcomes = []
    for row, b in enumerate(chunk):
        if not math.isnan(diverged_at[b]):
            outcomes.append(BatchOutcome(None, float(diverged_at[b]), int(steps[b]),
                                         int(rejected[b])))
            continue
        q = q_all[row]
        theta = q.sum(axis=1)
        proportional = par_all.Kp[b] * (par_all.theta_d[b] - theta)
        derivative = -par_all.Kv[b] * theta_dot[row]
        integral = integral_all[row]
        keep = slice(0, int(sizes[b]))
        outcomes.append(BatchOutcome(Trajectory(
            t=grids[b, keep].copy(), theta=theta[keep], theta_dot=theta_dot[row][keep],
            u=u[row][keep],
            estimate=integral[keep], q=q[keep].copy(),
            terms={"proportional": proportional[keep], "derivative": derivative[keep],
                   "integral": integral[keep]},
            solver_wall_s=wall_s, rhs_evaluations=int(steps[b]) * (n + 4),
        ), None, int(steps[b]), int(rejected[b])))
    return outcomes
