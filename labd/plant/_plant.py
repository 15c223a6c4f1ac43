"""The simulated manipulator: dynamics (2) stepped in fixed periods with zero-order hold."""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import numpy as np
from scipy.integrate import solve_ivp

from labd.core import Measurement
from labd.model import Chain, Disturbance, Matrix, Vector, mass_matrix, tip_pose
from labd.plant import _kernel as kernel
from labd.plant._dynamics import StiffRate, derivative, ros2_step

_KERNEL_DISTURBANCES = {
    "none": kernel.DISTURBANCE_NONE,
    "tip_moment": kernel.DISTURBANCE_MOMENT,
    "tip_force": kernel.DISTURBANCE_FORCE,
    "gravity": kernel.DISTURBANCE_GRAVITY,
}


def chain_arrays(chain: Chain) -> tuple[Matrix, Vector, Vector]:
    """``(c_ij, l_i, sum_k m_k a_ki)``: the chain as the kernel reads it."""
    return (np.ascontiguousarray(chain.coupling), np.ascontiguousarray(chain.lengths),
            np.ascontiguousarray(chain.gravity_arm))


class LaggedStep(NamedTuple):
    """A step computed ahead (``Plant.step_lagged_ahead``): where it started and ended."""

    generation: int
    t_start: float
    t_end: float
    y: Vector
    h: float
    theta: float
    evaluations: int


IntegratorName = Literal["ros2", "rodas3", "rk23", "radau"]
INTEGRATORS: tuple[str, ...] = ("ros2", "rodas3", "rk23", "radau")


class Plant:
    """A simulated soft manipulator with an optional disturbance that switches on mid-run.

    ``step(u, dt)`` holds the bending moment ``u`` [N m] for ``dt`` seconds, as the daemon's
    loop and the regulators do. The default integrator is labd's ROS2 with at most
    ``max_step_s`` per sub-step; ``"rodas3"`` is the compiled, error-controlled Rodas3 of
    :mod:`labd.plant.kernel` (``rtol``/``atol``; the sim rig's, a few microseconds a step),
    which also offers ``step_lagged`` (an input that relaxes as the regulators do);
    ``"rk23"`` (scipy's explicit Bogacki-Shampine, the ode23 analogue) and ``"radau"``
    (scipy's implicit Radau IIA) integrate the same equations, for benchmarks and cross-checks.
    """

    def __init__(
        self,
        chain: Chain,
        disturbance: Disturbance | None = None,
        *,
        q0: Vector | None = None,
        p0: Vector | None = None,
        t0: float = 0.0,
        integrator: IntegratorName = "ros2",
        max_step_s: float = 1e-3,
        rtol: float = 1e-6,
        atol: float = 1e-9,
    ) -> None:
        if integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {integrator!r}; choose from {INTEGRATORS}")
        if not max_step_s > 0:
            raise ValueError(f"max_step_s must be positive, got {max_step_s}")
        self.chain = chain
        self.disturbance = disturbance if disturbance is not None else Disturbance()
        self.integrator: IntegratorName = integrator
        self.max_step_s = max_step_s
        self.rtol = rtol
        self.atol = atol
        self._q = np.zeros(chain.n) if q0 is None else np.array(q0, dtype=np.float64)
        self._p = np.zeros(chain.n) if p0 is None else np.array(p0, dtype=np.float64)
        if self._q.shape != (chain.n,) or self._p.shape != (chain.n,):
            raise ValueError(f"q0 and p0 must have shape ({chain.n},)")
        self._t = float(t0)
        self._stiffness_block = chain.stiffness * np.eye(chain.n)
        self._damping_block = chain.damping * np.eye(chain.n)
        self._qdot: Vector | None = None  # M(q)^-1 p, computed when first asked for
        # Counts the changes of state or parameters (a step ahead starts from one of them).
        self._generation = 0
        self.rhs_evaluations = 0
        #: ``rodas3``: a step ending with a joint bent further [rad] raises FloatingPointError.
        self.joint_limit_rad = math.inf
        if integrator == "rodas3":
            kernel.warm()
            n = chain.n
            self._kernel_chain = chain_arrays(chain)
            self._kernel_h = kernel.FIRST_STEP_S
            inertia = float(np.mean(np.diag(mass_matrix(chain, np.zeros(n)))))
            self._kernel_atol = np.full(2 * n + 1, atol)
            self._kernel_atol[n : 2 * n] *= inertia
            # Built once and reused: the sim rig calls the kernel every tick.
            self._ipar = np.zeros(kernel.IPAR_SIZE, dtype=np.int64)
            self._fpar = np.zeros(kernel.FPAR_SIZE)
            self._ipar[kernel.I_N] = n
            self._fpar[kernel.F_K], self._fpar[kernel.F_D] = chain.stiffness, chain.damping
            self._fpar[kernel.F_LOWER], self._fpar[kernel.F_UPPER] = -math.inf, math.inf
            self._kernel_disturbance()
            # The state lives in one array the kernel advances in place; q and p view it.
            self._y = np.zeros(2 * n + 1)
            self._y[:n], self._y[n : 2 * n] = self._q, self._p
            self._q, self._p = self._y[:n], self._y[n : 2 * n]
            self._y_held = self._y[: 2 * n]
            self._atol_held = self._kernel_atol[: 2 * n]
        self._theta: float | None = None  # sum q, once asked for or given by the kernel

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self._t

    @property
    def q(self) -> Vector:
        """Joint angles [rad], shape (n,) (a copy)."""
        return self._q.copy()

    @property
    def p(self) -> Vector:
        """Joint momenta [N m s], shape (n,) (a copy)."""
        return self._p.copy()

    @property
    def qdot(self) -> Vector:
        """Joint rates [rad/s], shape (n,) (a copy)."""
        return self._rates().copy()

    def _rates(self) -> Vector:
        if self._qdot is None:
            M = mass_matrix(self.chain, self._q)
            self._qdot = np.linalg.solve(M, self._p).astype(np.float64)
        return self._qdot

    @property
    def theta(self) -> float:
        """Tip rotation ``sum q`` [rad]."""
        if self._theta is None:
            self._theta = float(self._q.sum())
        return self._theta

    @property
    def theta_dot(self) -> float:
        """Tip rotation rate [rad/s]."""
        return float(self._rates().sum())

    def tip(self) -> tuple[float, float]:
        """Tip position (x, y) [m] in the bending plane."""
        pose = tip_pose(self.chain, self._q)
        return pose.x, pose.y

    def measurement(self, phi: float = 0.0) -> Measurement:
        """The full-state measurement a simulated plant can give (Assumption 1)."""
        return Measurement(
            theta=self.theta, theta_dot=self.theta_dot, phi=phi, q=self.q, p=self.p
        )

    def set_disturbance(self, disturbance: Disturbance) -> None:
        """Replace the disturbance (takes effect from its own onset time)."""
        self._generation += 1
        self.disturbance = disturbance
        if self.integrator == "rodas3":
            self._kernel_disturbance()

    def _kernel_disturbance(self) -> None:
        self._ipar[kernel.I_DISTURBANCE] = _KERNEL_DISTURBANCES[self.disturbance.kind]
        self._fpar[kernel.F_D0] = self.disturbance.d0
        self._fpar[kernel.F_ONSET] = self.disturbance.onset_s

    def step(self, u: float, dt: float) -> None:
        """Advance ``dt`` seconds holding the input at ``u`` (zero-order hold)."""
        if not (math.isfinite(u) and math.isfinite(dt)) or dt <= 0:
            raise ValueError(f"step needs finite u and dt > 0, got u = {u}, dt = {dt}")
        self._generation += 1
        t_end = self._t + dt
        onset = self.disturbance.onset_s
        # The onset is a discontinuity: end a sub-interval on it, never step across it.
        if self.disturbance.kind != "none" and self._t < onset < t_end:
            self._advance(u, onset)
        self._advance(u, t_end)

    def step_lagged(self, u_start: float, u_target: float, lag_s: float, dt: float) -> float:
        """Advance ``dt`` seconds while the input relaxes from ``u_start`` to ``u_target``.

        ``u(t) = u_target + (u_start - u_target) exp(-t / lag_s)``: a first-order regulator
        lag, integrated with the plant (``rodas3`` only). Returns ``u`` at the end.
        """
        self._check_lagged(u_start, u_target, lag_s, dt)
        self._generation += 1
        # The kernel lands a step on the disturbance's onset by itself.
        self._ipar[kernel.I_LAW] = kernel.LAW_LAGGED
        self._y[2 * self.chain.n] = u_start
        t_end = self._t + dt
        self._kernel_call(self._y, self._kernel_atol, t_end, u_target, lag_s)
        return float(self._y[2 * self.chain.n])

    def _check_lagged(self, u_start: float, u_target: float, lag_s: float, dt: float) -> None:
        if self.integrator != "rodas3":
            raise ValueError("step_lagged needs the rodas3 integrator")
        if not (math.isfinite(u_start) and math.isfinite(u_target) and math.isfinite(lag_s)
                and math.isfinite(dt) and dt > 0 and lag_s > 0):
            values = (u_start, u_target, lag_s, dt)
            raise ValueError(f"step_lagged needs finite inputs, dt > 0 and lag_s > 0, got {values}")

    def rehearse_lagged(self, u_start: float, u_target: float, lag_s: float, dt: float) -> None:
        """``step_lagged``'s compiled call on a scratch copy of the state; changes nothing.

        The daemon's loop runs it just before a tick, so that the tick's own step
        finds the code and data in the CPU's caches. Raises as ``step_lagged`` would.
        """
        if self.integrator == "rodas3":
            self.step_lagged_ahead(u_start, u_target, lag_s, dt)

    def step_lagged_ahead(
        self, u_start: float, u_target: float, lag_s: float, dt: float
    ) -> LaggedStep:
        """``step_lagged`` computed on a scratch copy of the state, to :meth:`adopt` later.

        The sim rig computes the plant's motion until the next tick in the slack between
        ticks; the tick then only adopts it. Changes nothing; raises as
        ``step_lagged`` would. Adopted on the same state, the result is the one
        ``step_lagged`` with the same arguments gives, to the bit.
        """
        self._check_lagged(u_start, u_target, lag_s, dt)
        scratch = self._y.copy()
        scratch[2 * self.chain.n] = u_start
        self._ipar[kernel.I_LAW] = kernel.LAW_LAGGED
        kept = self._t, self._kernel_h, self._theta, self._qdot, self.rhs_evaluations
        try:
            self._kernel_call(scratch, self._kernel_atol, self._t + dt, u_target, lag_s)
            return LaggedStep(self._generation, kept[0], self._t, scratch, self._kernel_h,
                              self._theta if self._theta is not None else math.nan,
                              self.rhs_evaluations - kept[4])
        finally:
            self._t, self._kernel_h, self._theta, self._qdot, self.rhs_evaluations = kept

    def adopt(self, step: LaggedStep) -> bool:
        """Take a :meth:`step_lagged_ahead` result if it started from the present state.

        Returns False (and changes nothing) when the plant moved or changed since.
        """
        if step.generation != self._generation or step.t_start != self._t:
            return False
        self._generation += 1
        self._y[:] = step.y
        self._t, self._kernel_h, self._theta = step.t_end, step.h, step.theta
        self._qdot = None
        self.rhs_evaluations += step.evaluations
        return True

    def _kernel_call(
        self, y: Vector, atol: Vector, t_end: float, u_target: float, lag_s: float
    ) -> None:
        # One compiled call a tick and as little Python around it as can be: the sim rig's
        # loop runs it with its caches cold (other processes ran in between), where every
        # numpy or Python call costs tens of microseconds.
        coupling, lengths, arm = self._kernel_chain
        status, h, evaluations, theta = kernel.advance(
            coupling, lengths, arm, self._ipar, self._fpar, y, self._t, t_end, u_target, lag_s,
            self.rtol, atol, max(self.max_step_s, t_end - self._t), self.joint_limit_rad,
            self._kernel_h,
        )
        self.rhs_evaluations += evaluations
        if status != kernel.STATUS_OK:
            what = ("a joint went past its limit" if status == kernel.STATUS_JOINT
                    else f"status {status}")
            raise FloatingPointError(f"the plant's integration failed ({what})")
        self._t = t_end
        self._kernel_h = h
        self._theta = theta
        self._qdot = None

    def _advance(self, u: float, t_end: float) -> None:
        if self.integrator == "rodas3":
            self._ipar[kernel.I_LAW] = kernel.LAW_CONSTANT
            self._kernel_call(self._y_held, self._atol_held, t_end, u, 1.0)
            return
        if self.integrator == "ros2":
            span = t_end - self._t
            steps = max(1, math.ceil(span / self.max_step_s - 1e-9))
            h = span / steps
            n, chain, disturbance = self.chain.n, self.chain, self.disturbance

            K, D = self._stiffness_block, self._damping_block

            def rhs(t: float, y: Vector) -> StiffRate:
                f = derivative(chain, y[:n], y[n:], u, disturbance, t)
                return StiffRate(np.concatenate([f.qdot, f.pdot]), f.M, K, D)

            y, t = np.concatenate([self._q, self._p]), self._t
            for _ in range(steps):
                y = ros2_step(rhs, y, t, h, n)
                t += h
            self.rhs_evaluations += 2 * steps
            self._q, self._p = y[:n].copy(), y[n:].copy()
        else:
            self._advance_scipy(u, t_end)
        self._t = t_end
        self._qdot = None
        self._theta = None

    def _advance_scipy(self, u: float, t_end: float) -> None:
        n = self.chain.n
        # Evaluate d at the interval's end side of any onset: step() already split there.
        t_mid = 0.5 * (self._t + t_end)
        active = self.disturbance.active(t_mid)

        def rhs(t: float, y: Vector) -> Vector:
            f = derivative(
                self.chain, y[:n], y[n:], u, self.disturbance, t_mid if active else -math.inf
            )
            return np.concatenate([f.qdot, f.pdot])

        method = "RK23" if self.integrator == "rk23" else "Radau"
        solution = solve_ivp(
            rhs,
            (self._t, t_end),
            np.concatenate([self._q, self._p]),
            method=method,
            rtol=self.rtol,
            atol=self.atol,
        )
        if not solution.success:
            raise RuntimeError(f"{method} failed: {solution.message}")
        self.rhs_evaluations += int(solution.nfev)
        self._q = solution.y[:n, -1].copy()
        self._p = solution.y[n:, -1].copy()
