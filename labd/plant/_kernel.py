"""Compiled closed-loop dynamics and an adaptive Rosenbrock integrator for them (numba).

The same equations as :mod:`labd.plant._dynamics` and the laws of :mod:`labd.control`, written
once more as plain loops over arrays so numba can compile them: the plant (2), the input
limits, the PID's conditional integration, law (29), and law (10)+(26) with the estimates (5)
or (9). The laws arrive as numbers (``LAW_*`` codes and a parameter vector, built by
``labd.scenarios``), never as objects. ``tests/plant/test_kernel.py`` checks every right-hand
side here against the Python laws, so the two cannot drift apart unnoticed.

The integrator is Rodas3 (Sandu et al. 1997, in Hairer & Wanner's form): four stages, order 3
with an embedded order-2 estimate, L-stable and stiffly accurate, so the -7e4 1/s mode of the
Section 4.1 loop costs nothing once it has decayed. Each step runs in one mode (which side of
the input limits, whether the PID's integral is frozen, or sliding), so its stages and its
finite-difference Jacobian see one smooth field. A switching function that changes sign over a
step is located (guessed on the step's interpolant, bracketed by real steps), the step ends
there, the next mode is decided at the switch, and the next step restarts small. Where the
PID's integral freezes past a limit, the field jumps at ``v = limit``; when the fields of both
sides point into that surface the loop slides along it (Filippov): ``u`` stays at the limit
and the integral moves at the equivalent rate that keeps ``v`` there, until that rate leaves
the interval between the two sides' rates (0 and ``e``).

Compiled functions are cached next to this file (``__pycache__``): a fresh clone compiles once
(a few seconds), later processes load the cache.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
import numpy.typing as npt

from labd.model import Matrix, Vector

_Function = TypeVar("_Function", bound=Callable[..., Any])


def _compiled(function: _Function) -> _Function:
    return cast(_Function, numba.njit(cache=True, nogil=True)(function))


# Integer parameters (``ipar``).
I_N, I_LAW, I_ESTIMATOR, I_SHAPING, I_DISTURBANCE, I_LAW_N, I_READOUT = range(7)
IPAR_SIZE = 7
LAW_CONSTANT, LAW_PID, LAW_COMPACT, LAW_ENERGY_SHAPING, LAW_LAGGED = range(5)
ESTIMATOR_UNSTRUCTURED, ESTIMATOR_STRUCTURED = range(2)
SHAPING_STANDARD, SHAPING_LINEAR, SHAPING_NONLINEAR = range(3)
DISTURBANCE_NONE, DISTURBANCE_MOMENT, DISTURBANCE_FORCE, DISTURBANCE_GRAVITY = range(4)

# Float parameters (``fpar``).
(F_K, F_D, F_D0, F_ONSET, F_THETA_D, F_THETA_STAR, F_LOWER, F_UPPER, F_MODEL_K, F_MODEL_D,
 F_KV, F_KP, F_KM, F_ALPHA, F_GAMMA, F_PID_KP, F_PID_KV, F_PID_KI, F_U, F_LAG) = range(20)
FPAR_SIZE = 20

# Status codes of ``integrate``.
STATUS_OK, STATUS_NOT_FINITE, STATUS_JOINT, STATUS_THETA, STATUS_STEPS, STATUS_STEP_SIZE = range(6)

# Active set: which side of the limits u is on, and whether the PID's integral is frozen.
_SAT_NONE, _SAT_LOW, _SAT_HIGH = 0, 1, 2
_FROZEN = 3  # added to the saturation side
_SLIDING = 6  # added to the saturation side: the PID sliding along that limit (Filippov)
_FREE = -1  # no forced mode: decide from the state
#: ``rates``' mode for the PID sliding along its lower / upper limit.
MODE_SLIDING_LOW, MODE_SLIDING_HIGH = _SLIDING + _SAT_LOW, _SLIDING + _SAT_HIGH


@_compiled
def _reverse_cumsum(a: Vector, out: Vector) -> None:
    total = 0.0
    for i in range(a.size - 1, -1, -1):
        total += a[i]
        out[i] = total


@_compiled
def _direction(kind: int, phi: Vector, lengths: Vector, arm: Vector, out: Vector) -> None:
    """``f(q)`` of the disturbance ``kind`` (labd.model._disturbance)."""
    n = phi.size
    total = 0.0
    for i in range(n - 1, -1, -1):
        if kind == DISTURBANCE_MOMENT:
            out[i] = 1.0
        elif kind == DISTURBANCE_FORCE:
            total += lengths[i] * np.sin(phi[i])
            out[i] = total
        elif kind == DISTURBANCE_GRAVITY:
            total += arm[i] * np.cos(phi[i])
            out[i] = total
        else:
            out[i] = 0.0


@_compiled
def _cholesky_solve(A: Matrix, b: Vector, out: Vector) -> bool:
    """``out = A^-1 b`` for symmetric positive definite ``A`` (overwritten by its factor)."""
    n = b.size
    for j in range(n):
        acc = A[j, j]
        for k in range(j):
            acc -= A[j, k] * A[j, k]
        if not acc > 0.0:
            return False
        A[j, j] = np.sqrt(acc)
        for i in range(j + 1, n):
            acc = A[i, j]
            for k in range(j):
                acc -= A[i, k] * A[j, k]
            A[i, j] = acc / A[j, j]
    _cholesky_resolve(A, b, out)
    return True


@_compiled
def _lu_factor(A: Matrix, pivots: npt.NDArray[np.int64]) -> bool:
    """In-place LU with partial pivoting; False if ``A`` is singular or not finite."""
    size = A.shape[0]
    for k in range(size):
        best, row = -1.0, k
        for i in range(k, size):
            value = abs(A[i, k])
            if value > best:
                best, row = value, i
        if not (best > 0.0 and np.isfinite(best)):
            return False
        pivots[k] = row
        if row != k:
            for j in range(size):
                A[k, j], A[row, j] = A[row, j], A[k, j]
        inverse = 1.0 / A[k, k]
        for i in range(k + 1, size):
            A[i, k] *= inverse
            factor = A[i, k]
            if factor != 0.0:
                for j in range(k + 1, size):
                    A[i, j] -= factor * A[k, j]
    return True


@_compiled
def _lu_solve(LU: Matrix, pivots: npt.NDArray[np.int64], b: Vector) -> None:
    """Solve in place: ``b <- A^-1 b`` from ``_lu_factor``'s result."""
    size = b.size
    for k in range(size):
        row = pivots[k]
        if row != k:
            b[k], b[row] = b[row], b[k]
    for i in range(size):
        acc = b[i]
        for j in range(i):
            acc -= LU[i, j] * b[j]
        b[i] = acc
    for i in range(size - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, size):
            acc -= LU[i, j] * b[j]
        b[i] = acc / LU[i, i]


@_compiled
def _cholesky_resolve(L: Matrix, b: Vector, out: Vector) -> None:
    """``out = A^-1 b`` from the lower factor ``_cholesky_solve`` left in ``L``."""
    n = b.size
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * out[k]
        out[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = out[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * out[k]
        out[i] = acc / L[i, i]


# Rows of the scratch array ``S`` (shape (ROWS, n)) that ``rates`` works in.
_QDOT, _VQ, _PHI, _F, _DIST, _W, _SW, _R1, _R2 = range(9)
SCRATCH_ROWS = 9
TERMS_SIZE = 7


@_compiled
def rates(
    y: Vector, active: bool, coupling: Matrix, lengths: Vector, arm: Vector,
    ipar: npt.NDArray[np.int64], fpar: Vector, forced_mode: int, out: Vector,
    terms: Vector, S: Matrix, A: Matrix,
) -> int:
    """``ydot`` of the closed loop into ``out``; returns the active set it used.

    ``terms`` (``TERMS_SIZE``) receives ``[u, theta_dot, term1, term2, term3, estimate, v]``,
    the law's named parts as ``labd.control`` reports them and its output before the limits;
    ``S`` (``SCRATCH_ROWS`` x n) and ``A`` (n x n) are scratch. ``forced_mode = -1`` decides
    the saturation side and the anti-windup switch from the state; any other value holds them
    (a step's mode). ``_SLIDING + side`` is the PID sliding along that limit: ``u`` held there
    and the integral moving at Filippov's equivalent rate, the one that keeps ``v`` on it.
    """
    n = ipar[I_N]
    law = ipar[I_LAW]
    qdot, vq, phi, f = S[_QDOT], S[_VQ], S[_PHI], S[_F]
    disturbance, w, sw = S[_DIST], S[_W], S[_SW]
    # Plant terms: phi = T q, M = T^T (c_ij cos(phi_i - phi_j)) T, qdot = M^-1 p.
    total = 0.0
    for i in range(n):
        total += y[i]
        phi[i] = total
    for i in range(n):
        for j in range(n):
            A[i, j] = coupling[i, j] * np.cos(phi[i] - phi[j])
    for i in range(n - 2, -1, -1):
        for j in range(n):
            A[i, j] += A[i + 1, j]
    for j in range(n - 2, -1, -1):
        for i in range(n):
            A[i, j] += A[i, j + 1]
    if not _cholesky_solve(A, y[n : 2 * n], qdot):
        out[:] = np.nan
        return 0
    # vq = 1/2 qdot^T dM/dq qdot = -T^T (w * (S w)), w = T qdot.
    total = 0.0
    for i in range(n):
        total += qdot[i]
        w[i] = total
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += coupling[i, j] * np.sin(phi[i] - phi[j]) * w[j]
        sw[i] = -w[i] * acc
    _reverse_cumsum(sw, vq)
    theta = phi[n - 1]
    theta_dot = w[n - 1]
    lower, upper = fpar[F_LOWER], fpar[F_UPPER]
    theta_d, theta_star = fpar[F_THETA_D], fpar[F_THETA_STAR]
    d0_estimate = 0.0
    term1, term2, term3, estimate = 0.0, 0.0, 0.0, np.nan
    # The law's unlimited output v.
    if law == LAW_CONSTANT:
        v = fpar[F_U]
    elif law == LAW_LAGGED:
        v = y[2 * n]  # the regulators' lag: u relaxes towards F_U with time constant F_LAG
    elif law == LAW_PID:
        term1 = fpar[F_PID_KP] * (theta_d - theta)
        term2 = -fpar[F_PID_KV] * theta_dot
        term3 = fpar[F_PID_KI] * y[2 * n]
        estimate = term3
        v = term1 + term2 + term3
    else:
        km = fpar[F_KM]
        if law == LAW_COMPACT:
            u_es = fpar[F_MODEL_K] / ipar[I_LAW_N] * theta - fpar[F_KP] * km * (theta - theta_d)
            estimate_mean = y[2 * n]
            estimate = y[2 * n]
        else:
            k_model = fpar[F_MODEL_K]
            error = theta - theta_d
            shaping = ipar[I_SHAPING]
            if shaping == SHAPING_LINEAR:
                u_es = k_model / 2 * (theta - (n - 2) * theta_d / n) - fpar[F_KP] * km * error
            elif shaping == SHAPING_NONLINEAR:
                u_es = k_model / n * theta - fpar[F_KP] * km * error / (error * error + 1.0)
            else:
                u_es = k_model / n * theta - fpar[F_KP] * km * error
            alpha = fpar[F_ALPHA]
            if ipar[I_ESTIMATOR] == ESTIMATOR_STRUCTURED:
                _direction(ipar[I_DISTURBANCE], phi, lengths, arm, f)
                pf, fsum = 0.0, 0.0
                for i in range(n):
                    pf += y[n + i] * f[i]
                    fsum += f[i]
                d0_estimate = -alpha * pf + y[2 * n]
                estimate_mean = d0_estimate * fsum / n
                estimate = d0_estimate
            else:
                acc = 0.0
                for i in range(n):
                    acc += -alpha * y[n + i] + y[2 * n + i]
                estimate_mean = acc / n
                estimate = estimate_mean
                if ipar[I_READOUT] != DISTURBANCE_NONE:
                    # d0 = f^T d~ / f^T f on the known direction.
                    _direction(ipar[I_READOUT], phi, lengths, arm, disturbance)
                    fd, ff = 0.0, 0.0
                    for i in range(n):
                        fd += disturbance[i] * (-alpha * y[n + i] + y[2 * n + i])
                        ff += disturbance[i] * disturbance[i]
                    if ff > 1e-12:
                        estimate = fd / ff
        term1 = u_es
        term2 = -fpar[F_KV] / km * theta_dot
        term3 = (estimate_mean + fpar[F_KP] * km * (theta_star - theta_d)
                 - km * fpar[F_GAMMA] * (theta - theta_star))
        v = term1 + term2 + term3
    # Active set.
    if forced_mode == _FREE:
        if v < lower:
            side = _SAT_LOW
        elif v > upper:
            side = _SAT_HIGH
        else:
            side = _SAT_NONE
        frozen = False
        if law == LAW_PID and side != _SAT_NONE:
            error = theta_d - theta
            frozen = (side == _SAT_HIGH and error > 0) or (side == _SAT_LOW and error < 0)
    elif forced_mode >= _SLIDING:
        side = forced_mode - _SLIDING
        frozen = False
    else:
        side = forced_mode % _FROZEN
        frozen = forced_mode >= _FROZEN
    if side == _SAT_LOW:
        u = lower
    elif side == _SAT_HIGH:
        u = upper
    else:
        u = v
    # Plant (2). (The read-out above may have used the row; it is refilled here.)
    d0 = fpar[F_D0] if active else 0.0
    if d0 != 0.0:
        _direction(ipar[I_DISTURBANCE], phi, lengths, arm, disturbance)
    k, damping = fpar[F_K], fpar[F_D]
    for i in range(n):
        out[i] = qdot[i]
        pushed = d0 * disturbance[i] if d0 != 0.0 else 0.0
        out[n + i] = vq[i] - k * y[i] - damping * qdot[i] + u - pushed
    # The law's own states.
    if law == LAW_PID and forced_mode >= _SLIDING:
        # On the surface v = limit, z = (limit - Kp e + Kv theta_dot) / Ki, so
        # zdot = (Kp theta_dot + Kv theta_ddot) / Ki, theta_ddot = 1^T M^-1 (pdot - Mdot qdot).
        # Mdot qdot = T^T (Cdot w), (Cdot w)_i = -sum_j c_ij sin(phi_i - phi_j) (w_i - w_j) w_j.
        r, x = S[_R1], S[_R2]
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += coupling[i, j] * np.sin(phi[i] - phi[j]) * (w[i] - w[j]) * w[j]
            sw[i] = -acc
        _reverse_cumsum(sw, r)
        for i in range(n):
            r[i] = out[n + i] - r[i]
        _cholesky_resolve(A, r, x)
        theta_ddot = 0.0
        for i in range(n):
            theta_ddot += x[i]
        out[2 * n] = (fpar[F_PID_KP] * theta_dot + fpar[F_PID_KV] * theta_ddot) / fpar[F_PID_KI]
    elif law == LAW_PID:
        out[2 * n] = 0.0 if frozen else theta_d - theta
    elif law == LAW_LAGGED:
        out[2 * n] = (fpar[F_U] - y[2 * n]) / fpar[F_LAG]
    elif law == LAW_COMPACT:
        nl = ipar[I_LAW_N]
        balance = u - fpar[F_MODEL_K] / nl * theta - fpar[F_MODEL_D] / nl * theta_dot
        out[2 * n] = fpar[F_ALPHA] * (balance - y[2 * n])
    elif law == LAW_ENERGY_SHAPING:
        alpha = fpar[F_ALPHA]
        k_model, d_model = fpar[F_MODEL_K], fpar[F_MODEL_D]
        if ipar[I_ESTIMATOR] == ESTIMATOR_STRUCTURED:
            acc = 0.0
            for i in range(n):
                unforced = vq[i] - k_model * y[i] - d_model * qdot[i] + u
                acc += f[i] * (unforced - d0_estimate * f[i])
            out[2 * n] = alpha * acc
        else:
            for i in range(n):
                unforced = vq[i] - k_model * y[i] - d_model * qdot[i] + u
                out[2 * n + i] = alpha * (unforced - (-alpha * y[n + i] + y[2 * n + i]))
    terms[0] = u
    terms[1] = theta_dot
    terms[2] = term1
    terms[3] = term2
    terms[4] = term3
    terms[5] = estimate
    terms[6] = v
    if forced_mode >= _SLIDING:
        return forced_mode
    return side + (_FROZEN if frozen else 0)


@_compiled
def _error_norm(err: Vector, y0: Vector, y1: Vector, rtol: float, atol: Vector) -> float:
    total = 0.0
    for i in range(err.size):
        scale = atol[i] + rtol * max(abs(y0[i]), abs(y1[i]))
        total += (err[i] / scale) ** 2
    return float(np.sqrt(total / err.size))


@_compiled
def _hermite(
    y0: Vector, f0: Vector, y1: Vector, f1: Vector, h: float, s: float, out: Vector
) -> None:
    """Cubic Hermite interpolant at ``t0 + s h`` from both ends' values and slopes."""
    h00 = (1.0 + 2.0 * s) * (1.0 - s) ** 2
    h10 = s * (1.0 - s) ** 2
    h01 = s * s * (3.0 - 2.0 * s)
    h11 = s * s * (s - 1.0)
    for r in range(out.size):
        out[r] = h00 * y0[r] + h10 * h * f0[r] + h01 * y1[r] + h11 * h * f1[r]


def integrate(
    coupling: Matrix, lengths: Vector, arm: Vector, ipar: npt.NDArray[np.int64], fpar: Vector,
    y0: Vector, grid: Vector, rtol: float, atol: Vector, max_step: float,
    joint_limit: float, theta_limit: float, theta_grace: float, max_steps: int, h0: float,
) -> tuple[Matrix, Matrix, int, int, float, int, int, int, float]:
    """Integrate from ``grid[0]`` to ``grid[-1]``, sampling at every grid time.

    ``atol`` has one entry per state: the caller scales the momenta's by the chain's inertia.
    ``h0`` is the first step to try (a caller stepping repeatedly passes the last ``h``).
    Returns ``(Y, R, reached, status, t_status, evaluations, accepted, rejected, h)``: ``Y[i]``
    is the state and ``R[i]`` the ``rates`` terms at ``grid[i]`` for ``i <= reached``; past it
    the run stopped with ``status`` at ``t_status``. Steps are free (samples come from a cubic
    Hermite interpolant) except that they land on the disturbance onset and the end.
    """
    # The arrays are made here, not returned by the compiled code: numba boxes a returned
    # array by calling Python (``_numba_unpickle``), and a Ctrl-C that arrived while the
    # kernel ran (it holds no GIL, so Python handles the signal only then) raises inside that
    # call, which numba turns into a SystemError. Scalars box in C, so the KeyboardInterrupt
    # is raised here, after the call, as itself.
    Y = np.full((grid.size, y0.size), np.nan)
    R = np.full((grid.size, TERMS_SIZE), np.nan)
    stats = _integrate_into(Y, R, coupling, lengths, arm, ipar, fpar, y0, grid, rtol, atol,
                            max_step, joint_limit, theta_limit, theta_grace, max_steps, h0)
    return (Y, R, *stats)


@_compiled
def _validity(
    mode: int, y: Vector, ydot: Vector, terms: Vector, ipar: npt.NDArray[np.int64],
    fpar: Vector, g: Vector,
) -> None:
    """The two switching functions of ``mode`` at ``y`` into ``g``: positive while it holds.

    ``ydot`` and ``terms`` are ``rates(y)`` in that mode. Free: ``v - lower``, ``upper - v``.
    Saturated: how far ``v`` is past the limit, and (PID) the anti-windup condition's sign.
    Sliding: ``zdot`` strictly between the two sides' integral rates, 0 (frozen) and ``e``.
    """
    n = ipar[I_N]
    v = terms[6]
    lower, upper = fpar[F_LOWER], fpar[F_UPPER]
    theta = 0.0
    for i in range(n):
        theta += y[i]
    e = fpar[F_THETA_D] - theta
    g[0] = np.inf
    g[1] = np.inf
    if mode >= _SLIDING:
        sigma = 1.0 if mode - _SLIDING == _SAT_HIGH else -1.0
        zdot = ydot[2 * n]
        g[0] = sigma * zdot
        g[1] = sigma * (e - zdot)
        return
    side = mode % _FROZEN
    if side == _SAT_NONE:
        if lower > -np.inf:
            g[0] = v - lower
        if upper < np.inf:
            g[1] = upper - v
        return
    g[0] = lower - v if side == _SAT_LOW else v - upper
    if ipar[I_LAW] == LAW_PID:
        pushing = e if side == _SAT_HIGH else -e  # > 0: the error pushes further in: frozen
        g[1] = pushing if mode >= _FROZEN else -pushing


@_compiled
def _surface_mode(
    side: int, from_saturated: bool, y: Vector, active: bool, coupling: Matrix,
    lengths: Vector, arm: Vector, ipar: npt.NDArray[np.int64], fpar: Vector, scratch: Vector,
    terms: Vector, S: Matrix, A: Matrix,
) -> int:
    """The mode after reaching the limit ``side`` at ``y`` (``v`` on it), from either side.

    Where the PID's integral freezes on the saturated side, the vector field jumps there: if
    both sides' fields point into the surface (Filippov's equivalent integral rate lies
    strictly between theirs), the loop slides along it; else it goes where they point. Where
    the field is continuous (only ``u``'s slope changes), the state simply crosses.
    """
    n = ipar[I_N]
    theta = 0.0
    for i in range(n):
        theta += y[i]
    e = fpar[F_THETA_D] - theta
    sigma = 1.0 if side == _SAT_HIGH else -1.0
    frozen = ipar[I_LAW] == LAW_PID and sigma * e > 0.0
    if frozen and fpar[F_PID_KI] > 0.0:
        rates(y, active, coupling, lengths, arm, ipar, fpar, _SLIDING + side, scratch, terms,
              S, A)
        zdot = scratch[2 * n]
        if sigma * zdot > 0.0 and sigma * (e - zdot) > 0.0:
            return _SLIDING + side
        if sigma * zdot <= 0.0:
            return side + _FROZEN
        return _SAT_NONE
    if from_saturated:
        return _SAT_NONE
    return side + (_FROZEN if frozen else 0)


@_compiled
def _next_mode(
    mode: int, which: int, y: Vector, active: bool, coupling: Matrix, lengths: Vector,
    arm: Vector, ipar: npt.NDArray[np.int64], fpar: Vector, scratch: Vector, terms: Vector,
    S: Matrix, A: Matrix,
) -> int:
    """The mode after ``mode``'s switching function ``which`` (``_validity``) reached zero."""
    if mode >= _SLIDING:
        side = mode - _SLIDING
        return side + _FROZEN if which == 0 else _SAT_NONE
    side = mode % _FROZEN
    if side == _SAT_NONE:
        side = _SAT_LOW if which == 0 else _SAT_HIGH
        return _surface_mode(side, False, y, active, coupling, lengths, arm, ipar, fpar,
                             scratch, terms, S, A)
    if which == 0:
        return _surface_mode(side, True, y, active, coupling, lengths, arm, ipar, fpar,
                             scratch, terms, S, A)
    return side if mode >= _FROZEN else side + _FROZEN


@_compiled
def _onto_surface(y: Vector, side: int, theta_dot: float, ipar: npt.NDArray[np.int64],
                  fpar: Vector) -> None:
    """Set the PID's integral so that ``v`` is exactly on the limit ``side`` (no drift off)."""
    n = ipar[I_N]
    theta = 0.0
    for i in range(n):
        theta += y[i]
    limit = fpar[F_UPPER] if side == _SAT_HIGH else fpar[F_LOWER]
    y[2 * n] = (limit - fpar[F_PID_KP] * (fpar[F_THETA_D] - theta)
                + fpar[F_PID_KV] * theta_dot) / fpar[F_PID_KI]


@_compiled
def _rodas3_step(
    y: Vector, f0: Vector, J: Matrix, h: float, active: bool, mode: int, coupling: Matrix,
    lengths: Vector, arm: Vector, ipar: npt.NDArray[np.int64], fpar: Vector, rtol: float,
    atol: Vector, W: Matrix, pivots: npt.NDArray[np.int64], k1: Vector, k2: Vector, k3: Vector,
    k4: Vector, stage: Vector, f1: Vector, terms: Vector, S: Matrix, A: Matrix, y_out: Vector,
) -> float:
    """One Rodas3 step of ``h`` from ``y`` (rates ``f0``, Jacobian ``J``) into ``y_out``.

    Returns the error estimate's norm (NaN if the iteration matrix is singular).
    """
    size = y.size
    gamma = 0.5
    inverse_gh = 1.0 / (gamma * h)
    for r in range(size):
        for c in range(size):
            W[r, c] = -J[r, c]
        W[r, r] += inverse_gh
    if not _lu_factor(W, pivots):
        return np.nan
    k1[:] = f0
    _lu_solve(W, pivots, k1)
    for r in range(size):
        k2[r] = f0[r] + 4.0 / h * k1[r]
    _lu_solve(W, pivots, k2)
    for r in range(size):
        stage[r] = y[r] + 2.0 * k1[r]
    rates(stage, active, coupling, lengths, arm, ipar, fpar, mode, f1, terms, S, A)
    for r in range(size):
        k3[r] = f1[r] + (k1[r] - k2[r]) / h
    _lu_solve(W, pivots, k3)
    for r in range(size):
        stage[r] = y[r] + 2.0 * k1[r] + k3[r]
    rates(stage, active, coupling, lengths, arm, ipar, fpar, mode, f1, terms, S, A)
    for r in range(size):
        k4[r] = f1[r] + (k1[r] - k2[r] - 8.0 / 3.0 * k3[r]) / h
    _lu_solve(W, pivots, k4)
    for r in range(size):
        y_out[r] = stage[r] + k4[r]
    return _error_norm(k4, y, y_out, rtol, atol)


#: Bisections of the interpolant that guess where a switch is, and real steps that bracket it.
_GUESS_BISECTIONS, _BRACKET_STEPS = 25, 12

#: The first step after a switch [s].
_RESTART_STEP_S = 1e-5

#: Consecutive switches without the time advancing after which a step is taken in the mode the
#: state itself says (a grazing contact can make the switching logic go back and forth).
_MAX_STILL_SWITCHES = 8


@_compiled
def _integrate_into(
    Y: Matrix, R: Matrix,
    coupling: Matrix, lengths: Vector, arm: Vector, ipar: npt.NDArray[np.int64], fpar: Vector,
    y0: Vector, grid: Vector, rtol: float, atol: Vector, max_step: float,
    joint_limit: float, theta_limit: float, theta_grace: float, max_steps: int, h0: float,
) -> tuple[int, int, float, int, int, int, float]:
    """``integrate`` writing its samples into ``Y`` and ``R`` (NaN-filled, one row a sample).

    Every step runs in one mode (limit side, anti-windup state, or sliding), so each stage and
    the Jacobian see the same smooth field. After a step, a switching function of the mode
    that changed sign is located (a guess on the step's interpolant, then Illinois on real
    steps from the step's start), the step is cut there, and the next mode is decided at the
    switch (``_next_mode``).
    """
    n = ipar[I_N]
    size = y0.size
    samples = grid.size
    t_end = grid[samples - 1]
    has_disturbance = ipar[I_DISTURBANCE] != DISTURBANCE_NONE
    onset = fpar[F_ONSET]
    S = np.zeros((SCRATCH_ROWS, n))
    A = np.zeros((n, n))
    terms = np.zeros(TERMS_SIZE)
    f0, f1, f_end, f_start = np.empty(size), np.empty(size), np.empty(size), np.empty(size)
    k1, k2, k3, k4 = np.empty(size), np.empty(size), np.empty(size), np.empty(size)
    trial, y_new, y_sample = np.empty(size), np.empty(size), np.empty(size)
    scratch, stage, y_low, f_low = np.empty(size), np.empty(size), np.empty(size), np.empty(size)
    J, W = np.empty((size, size)), np.empty((size, size))
    pivots = np.zeros(size, dtype=np.int64)
    g_end, g_probe = np.empty(2), np.empty(2)
    y = y0.copy()
    evaluations, accepted, rejected = 0, 0, 0
    status, t_status = STATUS_OK, grid[0]
    theta_out_since = np.nan
    h = min(h0, max_step)
    t = grid[0]
    reached = -1
    next_sample = 0
    t_prev, h_taken = t, 1.0
    f0_active = has_disturbance and t >= onset
    mode = rates(y, f0_active, coupling, lengths, arm, ipar, fpar, _FREE, f0, terms, S, A)
    evaluations += 1
    step_mode = mode  # the mode of the last accepted step (its interpolant's samples)
    f0_ready = True  # f0 holds rates(y) in this mode, the disturbance on if f0_active
    still_switches = 0
    while status == STATUS_OK:
        # Samples at or before t: the first one, then those inside the last accepted step.
        while next_sample < samples and grid[next_sample] <= t + 1e-12 * max(1.0, abs(t)):
            ts = grid[next_sample]
            sample_mode = step_mode
            if next_sample == 0 or ts >= t:
                y_sample[:] = y
                sample_mode = mode
            else:
                _hermite(trial, f_start, y_new, f_end, h_taken, (ts - t_prev) / h_taken,
                         y_sample)
            if not np.all(np.isfinite(y_sample)):
                status, t_status = STATUS_NOT_FINITE, ts
                break
            worst = 0.0
            for j in range(n):
                worst = max(worst, abs(y_sample[j]))
            if worst > joint_limit:
                status, t_status = STATUS_JOINT, ts
                break
            theta = np.sum(y_sample[:n])
            if abs(theta) > theta_limit:
                if np.isnan(theta_out_since):
                    theta_out_since = ts
                if ts - theta_out_since >= theta_grace:
                    status, t_status = STATUS_THETA, ts
                    break
            else:
                theta_out_since = np.nan
            active = has_disturbance and ts >= onset
            rates(y_sample, active, coupling, lengths, arm, ipar, fpar, sample_mode, f1, terms,
                  S, A)
            evaluations += 1
            Y[next_sample] = y_sample
            R[next_sample] = terms
            reached = next_sample
            next_sample += 1
        if status != STATUS_OK or next_sample >= samples:
            break
        # One step, landing on the onset and on the end.
        land = t_end
        if has_disturbance and t < onset < t_end:
            land = onset
        span = land - t
        h_step = min(h, span)
        if span - h_step < 1e-12 * max(1.0, abs(land)):
            h_step = span
        active = has_disturbance and t + 0.5 * h_step >= onset
        if not (f0_ready and f0_active == active):
            if mode >= _SLIDING and f0_active != active:
                # The disturbance switched on: does the loop still slide?
                mode = _surface_mode(mode - _SLIDING, False, y, active, coupling, lengths, arm,
                                     ipar, fpar, scratch, terms, S, A)
                evaluations += 1
            rates(y, active, coupling, lengths, arm, ipar, fpar, mode, f0, terms, S, A)
            evaluations += 1
        f0_active = active
        # Jacobian by forward differences, in the step's mode.
        for j in range(size):
            delta = 1.4901161193847656e-08 * max(abs(y[j]), 1e-3)
            saved = y[j]
            y[j] = saved + delta
            rates(y, active, coupling, lengths, arm, ipar, fpar, mode, f1, terms, S, A)
            y[j] = saved
            for r in range(size):
                J[r, j] = (f1[r] - f0[r]) / delta
        evaluations += size
        while True:
            if accepted + rejected >= max_steps:
                status, t_status = STATUS_STEPS, t
                break
            error = _rodas3_step(y, f0, J, h_step, active, mode, coupling, lengths, arm, ipar,
                                 fpar, rtol, atol, W, pivots, k1, k2, k3, k4, stage, f1, terms,
                                 S, A, y_new)
            evaluations += 2
            if not (np.isfinite(error) and error <= 1.0):
                rejected += 1
                factor = 0.2 if not np.isfinite(error) else max(0.1, 0.9 * error ** (-1.0 / 3.0))
                h_step *= factor
                h = h_step
                if h_step < 1e-13 * max(1.0, abs(t)):
                    status, t_status = STATUS_STEP_SIZE, t
                    break
                continue
            accepted += 1
            f_end_mode = rates(y_new, active, coupling, lengths, arm, ipar, fpar, mode, f_end,
                               terms, S, A)
            evaluations += 1
            if mode >= _SLIDING:
                _onto_surface(y_new, f_end_mode - _SLIDING, terms[1], ipar, fpar)
            _validity(mode, y_new, f_end, terms, ipar, fpar, g_end)
            t_prev = t
            trial[:] = y  # the step's start, for the interpolant
            f_start[:] = f0
            h_taken = h_step
            step_mode = mode
            factor = 5.0 if error == 0.0 else min(5.0, 0.9 * error ** (-1.0 / 3.0))
            switched = g_end[0] < 0.0 or g_end[1] < 0.0
            if not switched or still_switches >= _MAX_STILL_SWITCHES:
                t = land if h_step == span else t + h_step
                y[:] = y_new
                if still_switches >= _MAX_STILL_SWITCHES:
                    mode = rates(y, active, coupling, lengths, arm, ipar, fpar, _FREE, f1,
                                 terms, S, A)
                    evaluations += 1
                    f0_ready = False
                else:
                    f0[:] = f_end
                    f0_ready = True
                still_switches = 0
                # A step cut short to land does not shrink the next one.
                h = min(max_step, max(h, h_step) if h_step == span else h_step * factor)
                break
            # A switch inside the step: the earliest zero of a function that went negative,
            # first guessed on the interpolant, then bracketed by real steps from y (the
            # interpolant is poor inside a step across which a fast mode decayed).
            s_switch, which = 2.0, -1
            for k in range(2):
                if not g_end[k] < 0.0:
                    continue
                lo, hi = 0.0, 1.0
                for _ in range(_GUESS_BISECTIONS):
                    mid = 0.5 * (lo + hi)
                    _hermite(trial, f0, y_new, f_end, h_step, mid, y_sample)
                    rates(y_sample, active, coupling, lengths, arm, ipar, fpar, mode, scratch,
                          terms, S, A)
                    _validity(mode, y_sample, scratch, terms, ipar, fpar, g_probe)
                    if g_probe[k] < 0.0:
                        hi = mid
                    else:
                        lo = mid
                evaluations += _GUESS_BISECTIONS
                if hi < s_switch:
                    s_switch, which = hi, k
            rates(y, active, coupling, lengths, arm, ipar, fpar, mode, scratch, terms, S, A)
            _validity(mode, y, scratch, terms, ipar, fpar, g_probe)
            evaluations += 1
            h_low, g_low = 0.0, max(g_probe[which], 0.0)
            h_high, g_high = h_step, g_end[which]
            y_low[:] = y
            f_low[:] = f0
            h_try = s_switch * h_step
            kept_side = 0
            for _ in range(_BRACKET_STEPS):
                width = h_high - h_low
                if width <= 1e-9 * h_step + 1e-15 * max(1.0, abs(t)):
                    break
                if not (h_low + 1e-3 * width < h_try < h_high - 1e-3 * width):
                    h_try = h_low + 0.5 * width
                _rodas3_step(y, f0, J, h_try, active, mode, coupling, lengths, arm, ipar, fpar,
                             rtol, atol, W, pivots, k1, k2, k3, k4, stage, f1, terms, S, A,
                             y_sample)
                rates(y_sample, active, coupling, lengths, arm, ipar, fpar, mode, scratch,
                      terms, S, A)
                if mode >= _SLIDING:
                    _onto_surface(y_sample, mode - _SLIDING, terms[1], ipar, fpar)
                _validity(mode, y_sample, scratch, terms, ipar, fpar, g_probe)
                evaluations += 3
                g_try = g_probe[which]
                if g_try < 0.0:
                    h_high, g_high = h_try, g_try
                    if kept_side == -1:
                        g_low *= 0.5  # Illinois: the same end twice, halve the other's weight
                    kept_side = -1
                else:
                    h_low, g_low = h_try, g_try
                    y_low[:] = y_sample
                    f_low[:] = scratch
                    if kept_side == 1:
                        g_high *= 0.5
                    kept_side = 1
                h_try = h_high - g_high * (h_high - h_low) / (g_high - g_low)
            # The step ends at the switch: its interpolant is the sub-step's.
            y_new[:] = y_low
            f_end[:] = f_low
            h_taken = h_low if h_low > 0.0 else h_step
            y_sample[:] = y_low
            t_switch = t + h_low
            if t_switch - t <= 1e-13 * max(1.0, abs(t)):
                still_switches += 1
            else:
                still_switches = 0
            t = t_switch
            y[:] = y_sample
            mode = _next_mode(mode, which, y, active, coupling, lengths, arm, ipar, fpar,
                              scratch, terms, S, A)
            evaluations += 1
            if mode >= _SLIDING:
                rates(y, active, coupling, lengths, arm, ipar, fpar, mode, scratch, terms, S, A)
                evaluations += 1
                _onto_surface(y, mode - _SLIDING, terms[1], ipar, fpar)
            f0_ready = False
            # Restart small: a mode the switch excites (the chain's own, lightly damped, once u
            # stops feeding back) must be seen by the error estimate, which a step far longer
            # than its period damps away unnoticed (both embedded solutions are L-stable).
            h = min(max_step, h_step * min(1.0, factor), _RESTART_STEP_S)
            break
    return reached, status, t_status, evaluations, accepted, rejected, h


@_compiled
def advance(
    coupling: Matrix, lengths: Vector, arm: Vector, ipar: npt.NDArray[np.int64], fpar: Vector,
    y: Vector, t0: float, t1: float, u_target: float, lag: float, rtol: float, atol: Vector,
    max_step: float, joint_limit: float, h0: float,
) -> tuple[int, float, int, float]:
    """One stretch of an open-loop input, ``y`` advanced in place: the sim rig's tick.

    The law is ``ipar[I_LAW]`` (LAW_CONSTANT, ``y = [q, p]``, or LAW_LAGGED, ``y = [q, p, u]``
    with ``u`` relaxing to ``u_target`` with time constant ``lag``). One compiled call, so a
    tick runs no numpy from Python. Returns ``(status, h, evaluations, theta)``; ``y`` is
    left as it was unless the status is STATUS_OK.
    """
    fpar[F_U] = u_target
    fpar[F_LAG] = lag
    grid = np.empty(2)
    grid[0] = t0
    grid[1] = t1
    Y = np.full((2, y.size), np.nan)
    R = np.full((2, TERMS_SIZE), np.nan)
    reached, status, _, evaluations, _, _, h = _integrate_into(
        Y, R, coupling, lengths, arm, ipar, fpar, y, grid, rtol, atol, max_step, joint_limit,
        np.inf, np.inf, 1_000_000, h0)
    theta = np.nan
    if status == STATUS_OK and reached == 1:
        y[:] = Y[1]
        theta = np.sum(y[: ipar[I_N]])
    elif status == STATUS_OK:
        status = STATUS_NOT_FINITE
    return status, h, evaluations, theta


#: The first step of a fresh run [s].
FIRST_STEP_S = 1e-5


def warm() -> None:
    """Compile (once after a clone) or load ``integrate`` and ``advance`` now, not at first use.

    A one-sample call with the argument types every caller uses, so no caller pays it later.
    """
    n = 1
    ipar = np.zeros(IPAR_SIZE, dtype=np.int64)
    ipar[I_N] = n
    integrate(np.ones((n, n)), np.ones(n), np.ones(n), ipar, np.zeros(FPAR_SIZE),
              np.zeros(2 * n), np.zeros(1), 1e-6, np.full(2 * n, 1e-9), 0.1, 10.0, 10.0, 0.1,
              10, FIRST_STEP_S)
    advance(np.ones((n, n)), np.ones(n), np.ones(n), ipar, np.zeros(FPAR_SIZE),
            np.zeros(2 * n), 0.0, 0.0, 0.0, 1.0, 1e-6, np.full(2 * n, 1e-9), 0.1, 10.0,
            FIRST_STEP_S)
