"""The PID's conditional integration in modes, for scipy's solvers (radau, rk23).

The anti-windup makes the PID's field discontinuous at ``v = limit`` (``v`` its unlimited
output): past the limit, with the error pushing further, the integral is frozen
(``zdot = 0``); inside, it runs (``zdot = e``). A solver that follows the state's side
chatters across that surface when both sides' fields point into it, and scipy's Radau then
stops ("Required step size is less than spacing between numbers"). Here each
``solve_ivp`` call runs one mode, a smooth field:

- ``side = 0``: ``u = v`` inside the limits, the integral runs;
- ``side = -1 / +1``: ``u`` held at the lower / upper limit, the integral runs or is frozen;
- sliding (Filippov) along that limit: ``u`` held there and the integral at the equivalent
  rate that keeps ``v`` on it, ``zdot_eq = (Kp thetadot + Kv thetaddot) / Ki``.

Each mode's switching functions (positive while it holds) are solve_ivp's terminal events;
at a zero the next mode is decided from the fields on both sides, and integration restarts
in it. The rules are those of labd.plant's compiled kernel (the default solver), written
here once more from the equations so the two solvers cross-check each other.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.integrate import solve_ivp

from labd.control import PIDController
from labd.core import Reference
from labd.model import Chain, Disturbance, Vector, mass_matrix, velocity_quadratic

Integral = Literal["runs", "frozen", "slides"]

#: Zero-length segments in a row (a switch at once undone) after which a short stretch is
#: taken in the mode the state itself says, without switching (a grazing contact).
MAX_STILL_SWITCHES = 8
#: That stretch [s].
ESCAPE_SPAN_S = 1e-6


class SolverFailure(RuntimeError):
    """scipy's solver gave up; ``t`` and ``y`` are its last accepted time and state."""

    def __init__(self, message: str, t: float, y: Vector) -> None:
        super().__init__(message)
        self.t, self.y = t, y


@dataclass(frozen=True)
class Mode:
    """``side``: 0 inside the limits, -1 held at the lower, +1 at the upper one."""

    side: int
    integral: Integral


FREE = Mode(0, "runs")


@dataclass(frozen=True)
class _Field:
    """The loop's rates in one mode at one state, and what the switching functions need."""

    ydot: Vector
    v: float
    e: float


class PIDModes:
    """Advances ``y = [q, p, z]`` (``z`` the integral of the error) of a PID loop in modes.

    ``advance(y, t0, t1)`` integrates one sample interval with scipy's ``method`` at
    ``rtol``/``atol``; the mode carries over from one interval to the next. The disturbance
    is on or off for a whole interval (the sample grid holds its onset). ``count`` is called
    once per evaluation of the field (right-hand sides and switching functions alike).
    """

    def __init__(
        self, chain: Chain, disturbance: Disturbance, pid: PIDController, reference: Reference,
        method: Literal["Radau", "RK23"], rtol: float, atol: float, count: Callable[[], None],
    ) -> None:
        self.chain, self.disturbance, self.pid = chain, disturbance, pid
        self.theta_d = reference.theta_d
        self.lower, self.upper = pid.limits.lower, pid.limits.upper
        self.method, self.rtol = method, rtol
        self._count = count
        self._n = chain.n
        # One atol for every state, as scipy's path has for the other laws. (Scaling the
        # momenta's by the inertia, as the kernel does, sets it below what Radau's Newton
        # iterations resolve at rest: 1.3 million right-hand sides for the Fig. 2 PID.)
        self.atol = atol
        self.mode: Mode | None = None  # decided from the state at the first interval
        self._active: bool | None = None

    # -- the field --------------------------------------------------------------------------

    def limit(self, side: int) -> float:
        """The limit ``u`` is held at on ``side`` (-1 lower, +1 upper)."""
        return self.upper if side > 0 else self.lower

    def field(self, y: Vector, mode: Mode, active: bool) -> _Field:
        """Plant (2) under the PID in ``mode``; ``active``: the disturbance acts."""
        self._count()
        chain, pid, n = self.chain, self.pid, self._n
        q, p, z = y[:n], y[n : 2 * n], float(y[2 * n])
        M = mass_matrix(chain, q)
        qdot: Vector = np.linalg.solve(M, p).astype(np.float64)
        e = self.theta_d - float(q.sum())
        theta_dot = float(qdot.sum())
        v = pid.Kp * e - pid.Kv * theta_dot + pid.Ki * z
        u = v if mode.side == 0 else self.limit(mode.side)
        pdot: Vector = (velocity_quadratic(chain, q, qdot) - chain.stiffness * q
                        - chain.damping * qdot + u)
        if active:
            pdot = pdot - self.disturbance.d0 * self.disturbance.direction(chain, q)
        if mode.integral == "runs":
            zdot = e
        elif mode.integral == "frozen":
            zdot = 0.0
        else:
            # On the surface v = limit: z = (limit - Kp e + Kv thetadot) / Ki, so
            # zdot = (Kp thetadot + Kv thetaddot) / Ki, thetaddot = 1^T qddot with
            # M qddot = pdot - Mdot qdot (p = M qdot).
            qddot = np.linalg.solve(M, pdot - self._mdot_qdot(q, qdot))
            zdot = (pid.Kp * theta_dot + pid.Kv * float(qddot.sum())) / pid.Ki
        return _Field(np.concatenate([qdot, pdot, [zdot]]), v, e)

    def _mdot_qdot(self, q: Vector, qdot: Vector) -> Vector:
        """``Mdot qdot`` for ``M = T^T C T``, ``C_ij = c_ij cos(phi_i - phi_j)``, ``phi = T q``.

        ``Cdot_ij = -c_ij sin(phi_i - phi_j) (w_i - w_j)`` with ``w = T qdot``, so
        ``(Cdot w)_i = -(w_i (S w)_i - (S (w * w))_i)``, ``S_ij = c_ij sin(phi_i - phi_j)``.
        """
        T = self.chain.lower_ones
        phi, w = T @ q, T @ qdot
        S = self.chain.coupling * np.sin(phi[:, None] - phi[None, :])
        cdot_w = -(w * (S @ w) - S @ (w * w))
        result: Vector = T.T @ cdot_w
        return result

    def state_mode(self, y: Vector) -> Mode:
        """The mode the state itself says: the side ``v`` is on, frozen if ``e`` pushes on."""
        f = self.field(y, FREE, False)
        side = -1 if f.v < self.lower else 1 if f.v > self.upper else 0
        if side == 0:
            return FREE
        return Mode(side, "frozen" if side * f.e > 0 else "runs")

    def switching(self, y: Vector, mode: Mode, active: bool) -> tuple[float, float]:
        """``mode``'s two switching functions at ``y``: both positive while it holds.

        Inside: ``v - lower``, ``upper - v``. Held at a limit: how far ``v`` is past it, and
        the anti-windup condition's sign (frozen while the error pushes further). Sliding:
        ``zdot_eq`` strictly between the two sides' integral rates, 0 and ``e``.
        """
        f = self.field(y, mode, active)
        sigma = mode.side
        if mode.integral == "slides":
            zdot = float(f.ydot[2 * self._n])
            return sigma * zdot, sigma * (f.e - zdot)
        if sigma == 0:
            return f.v - self.lower, self.upper - f.v
        pushing = sigma * f.e
        return sigma * (f.v - self.limit(sigma)), pushing if mode.integral == "frozen" else -pushing

    def surface_mode(self, side: int, from_saturated: bool, y: Vector, active: bool) -> Mode:
        """The mode once ``v`` reached the limit ``side`` at ``y``, from either side of it.

        Where the integral freezes on the saturated side the field jumps at the surface: if
        both sides' fields point into it (``zdot_eq`` strictly between 0 and ``e``) the loop
        slides; else it goes where they point. Elsewhere only ``u``'s slope changes there,
        and the state crosses.
        """
        e = self.theta_d - float(y[: self._n].sum())
        freezes = side * e > 0
        if freezes and self.pid.Ki > 0:
            zdot = float(self.field(y, Mode(side, "slides"), active).ydot[2 * self._n])
            if side * zdot > 0 and side * (e - zdot) > 0:
                return Mode(side, "slides")
            if side * zdot <= 0:
                return Mode(side, "frozen")
            return FREE
        if from_saturated:
            return FREE
        return Mode(side, "frozen" if freezes else "runs")

    def next_mode(self, mode: Mode, which: int, y: Vector, active: bool) -> Mode:
        """The mode after ``mode``'s switching function ``which`` reached zero at ``y``."""
        if mode.integral == "slides":
            return Mode(mode.side, "frozen") if which == 0 else FREE
        if mode.side == 0:
            return self.surface_mode(-1 if which == 0 else 1, False, y, active)
        if which == 0:
            return self.surface_mode(mode.side, True, y, active)
        return Mode(mode.side, "runs" if mode.integral == "frozen" else "frozen")

    def onto_surface(self, y: Vector, side: int) -> Vector:
        """``y`` with the integral set so that ``v`` is exactly the limit (no drift off it)."""
        n, pid = self._n, self.pid
        M = mass_matrix(self.chain, y[:n])
        qdot: Vector = np.linalg.solve(M, y[n : 2 * n]).astype(np.float64)
        e = self.theta_d - float(y[:n].sum())
        out = y.copy()
        out[2 * n] = (self.limit(side) - pid.Kp * e + pid.Kv * float(qdot.sum())) / pid.Ki
        return out

    # -- integration ------------------------------------------------------------------------

    def advance(self, y: Vector, t0: float, t1: float) -> Vector:
        """``y`` at ``t1`` from ``y`` at ``t0``; raises SolverFailure if scipy gives up."""
        # The disturbance is on or off for the whole interval, decided at its middle (a
        # stage at t1 == onset must not switch it on).
        active = self.disturbance.active(0.5 * (t0 + t1))
        if self.mode is None:
            self.mode = self.state_mode(y)
        elif active != self._active and self.mode.integral == "slides":
            # The disturbance switched on: the fields changed, does the loop still slide?
            self.mode = self.surface_mode(self.mode.side, False, y, active)
        self._active = active
        t, still = t0, 0
        end = t1 - 1e-12 * max(1.0, abs(t1))
        while t < end:
            mode = self.mode
            escape = still >= MAX_STILL_SWITCHES
            if escape:  # a grazing contact: a short stretch in the state's own mode
                mode = self.mode = self.state_mode(y)
            t_stop = min(t1, t + ESCAPE_SPAN_S) if escape else t1
            events, whiches = ([], []) if escape else self._events(mode, active, t)
            solution = solve_ivp(
                lambda _, yy, mode=mode: self.field(yy, mode, active).ydot,
                (t, t_stop), y, method=self.method, rtol=self.rtol, atol=self.atol,
                events=events or None,
            )
            if not solution.success:
                raise SolverFailure(f"{self.method.lower()} failed: {solution.message}",
                                    float(solution.t[-1]), solution.y[:, -1].copy())
            t_end, y = float(solution.t[-1]), solution.y[:, -1].copy()
            if mode.integral == "slides":
                y = self.onto_surface(y, mode.side)
            if solution.status == 1:  # a switching function reached zero
                fired = min((k for k in range(len(events)) if solution.t_events[k].size),
                            key=lambda k: float(solution.t_events[k][0]))
                which = whiches[fired]
                still = still + 1 if t_end - t <= 1e-13 * max(1.0, abs(t)) else 0
                self.mode = self.next_mode(mode, which, y, active)
                if self.mode.integral == "slides":
                    y = self.onto_surface(y, self.mode.side)
            elif escape:
                still = 0
            t = t_end
        return y

    def _events(
        self, mode: Mode, active: bool, t_start: float
    ) -> tuple[list[Callable[[float, Vector], float]], list[int]]:
        """``mode``'s finite switching functions as terminal events (crossing downwards).

        Also which switching function each event is (0 or 1). Both are evaluated together,
        once per state the solver asks about. solve_ivp sees only sign changes, so one a
        hair below zero at ``t_start`` (a switch's rounding) reads as zero there: if it goes
        on below, the event fires at once and the mode is left, as the kernel, which checks
        the sign at each step's end, would.
        """
        events: list[Callable[[float, Vector], float]] = []
        whiches: list[int] = []
        last: list[tuple[bytes, tuple[float, float]]] = []

        def values(y: Vector) -> tuple[float, float]:
            key = y.tobytes()
            if not last or last[0][0] != key:
                last[:] = [(key, self.switching(y, mode, active))]
            return last[0][1]

        for which in range(2):
            if mode.side == 0 and not math.isfinite(self.lower if which == 0 else self.upper):
                continue  # no limit on that side: nothing to reach

            def event(t: float, y: Vector, which: int = which) -> float:
                g = values(y)[which]
                return max(g, 0.0) if t == t_start else g

            event.terminal = True  # type: ignore[attr-defined]
            event.direction = -1  # type: ignore[attr-defined]
            events.append(event)
            whiches.append(which)
        return events, whiches
