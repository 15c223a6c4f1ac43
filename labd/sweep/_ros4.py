"""The sweep's PID integrator compiled (numba): ROS4 steps, one variant after another.

The method, step control and samples are those ``_batched`` describes. In numpy the steps
had to be vectorised over variants, since on 3x3 arrays the per-call overhead was
everything; compiled, a 3x3 loop costs nanoseconds and variants stacked in lockstep gain
nothing, so ``integrate_variants`` runs a whole chunk in one call, variant by variant, each
with its own steps, and no Python runs between steps.

The right-hand side is the chain's (2) with the PID and its conditional integration, as in
``labd.plant``'s kernel, plus what the stage systems need: M and d(pdot)/d(qdot) at the step's
start, written out. Results go into arrays the caller made: numba boxes a returned array by
calling Python, where a pending Ctrl-C would turn into a SystemError (see the plant kernel).

Compiled functions are cached next to this file (``__pycache__``): a fresh clone compiles
once (``scripts/setup`` does it, through ``warm``), later processes load the cache. That is
also why the small LU routine is this module's own and not imported from the kernel: numba
keys a cache on the caller's file alone, so an edit of a compiled callee in another file would
leave this module's cached machine code calling the old version.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
_Function = TypeVar("_Function", bound=Callable[..., Any])


def _compiled(function: _Function) -> _Function:
    return cast(_Function, numba.njit(cache=True, nogil=True)(function))


def _inlined(function: _Function) -> _Function:
    # Compiled into each caller: a call passing a dozen arrays cost as much as the right-hand
    # side's body (1.46 against 1.20 ms of CPU a variant; 4 times the compile time).
    return cast(_Function, numba.njit(cache=True, nogil=True, inline="always")(function))


# Columns of the per-variant parameter array ``par`` (B, PAR_SIZE).
P_K, P_DAMPING, P_D0, P_ONSET, P_KP, P_KV, P_KI, P_LOWER, P_UPPER, P_THETA_D = range(10)
PAR_SIZE = 10
# The disturbance's kind (one for the whole chunk).
KIND_NONE, KIND_MOMENT, KIND_FORCE, KIND_GRAVITY = range(4)
KINDS = {"none": KIND_NONE, "tip_moment": KIND_MOMENT, "tip_force": KIND_FORCE,
         "gravity": KIND_GRAVITY}
# Columns of ``counts`` (B, COUNTS_SIZE).
C_STEPS, C_REJECTED, C_EVALUATIONS = range(3)
COUNTS_SIZE = 3
# Columns of ``outputs`` (B, samples, OUTPUTS_SIZE).
O_U, O_THETA_DOT = range(2)
OUTPUTS_SIZE = 2

# ROS4 (Shampine's L-stable choice), the KPP formulation: G = I/(h gamma) - J,
# G K_i = f(y + sum_j a_ij K_j) + sum_j c_ij K_j / h; y+ = y + sum m_i K_i; err = sum e_i K_i.
_GAMMA = 0.57282
_A21 = 2.0
_A31, _A32 = 1.867943637803922, 0.2344449711399156
_C21 = -7.137615036412310
_C31, _C32 = 2.580708087951457, 0.6515950076447975
_C41, _C42, _C43 = -2.137148994382534, -0.3214669691237626, -0.6949742501781779
_M1, _M2, _M3, _M4 = 2.255570073418735, 0.2870493262186792, 0.4353179431840180, 1.093502252409163
_E1, _E2, _E3, _E4 = (-0.2815431932141155, -0.07276199124938920, -0.1082196201495311,
                      -1.093502252409163)
_ORDER = 4.0

# Rows of the scratch array ``v`` (_V_ROWS, n) that ``_rates`` works in.
_PHI, _QDOT, _W, _SW, _COS, _SIN = range(6)
_V_ROWS = 6


@_inlined
def _velocities(n: int, coupling: Array, y: Array, M: Array, L: Array, v: Array) -> bool:
    """phi, their cos and sin, M(q), qdot = M^-1 p and w = T qdot, into ``M`` and ``v``.

    False if M is not positive definite (a state no longer finite).
    """
    phi, qdot, w = v[_PHI], v[_QDOT], v[_W]
    cos, sin = v[_COS], v[_SIN]
    total = 0.0
    for i in range(n):
        total += y[i]
        phi[i] = total
        cos[i], sin[i] = np.cos(total), np.sin(total)
    # M = T^T (c_ij cos(phi_i - phi_j)) T: sums over i >= a, j >= b. (The differences' cos
    # from the angles': 2n transcendentals, not n^2.)
    for i in range(n):
        for j in range(n):
            M[i, j] = coupling[i, j] * (cos[i] * cos[j] + sin[i] * sin[j])
    for i in range(n - 2, -1, -1):
        for j in range(n):
            M[i, j] += M[i + 1, j]
    for j in range(n - 2, -1, -1):
        for i in range(n):
            M[i, j] += M[i, j + 1]
    # qdot = M^-1 p by Cholesky into L (M is kept for the stage systems).
    for j in range(n):
        acc = M[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            return False
        L[j, j] = np.sqrt(acc)
        for i in range(j + 1, n):
            acc = M[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
    for i in range(n):
        acc = y[n + i]
        for k in range(i):
            acc -= L[i, k] * qdot[k]
        qdot[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = qdot[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * qdot[k]
        qdot[i] = acc / L[i, i]
    total = 0.0
    for i in range(n):
        total += qdot[i]
        w[i] = total
    return True


@_inlined
def _input(n: int, par: Array, y: Array, v: Array) -> tuple[float, float, float]:
    """The PID's ``(unlimited, u, error)`` once ``_velocities`` has filled ``v``."""
    error = par[P_THETA_D] - v[_PHI, n - 1]
    unlimited = par[P_KP] * error - par[P_KV] * v[_W, n - 1] + par[P_KI] * y[2 * n]
    return unlimited, min(max(unlimited, par[P_LOWER]), par[P_UPPER]), error


@_inlined
def _rates(
    n: int, coupling: Array, lengths: Array, arm: Array, par: Array, kind: int, y: Array,
    disturbed: bool, slopes: bool, out: Array, M: Array, Q: Array, L: Array, S: Array,
    v: Array,
) -> tuple[float, float]:
    """``ydot`` of ``y = [q, p, x]`` into ``out`` and M(q) into ``M`` (NaN if not finite).

    With ``slopes``, also ``Q = d pdot / d qdot`` into ``Q``, and returns ``(g,
    integrating)``: ``g = d pdot_i / d x`` (the same for every i) and ``integrating`` 1, or
    0 while anti-windup freezes the integral (both 0 without ``slopes``). ``L``, ``S``
    (n x n) and ``v`` (``_V_ROWS`` x n) are scratch.
    """
    if not _velocities(n, coupling, y, M, L, v):
        out[:] = np.nan
        return 0.0, 0.0
    qdot, w, sw, cos, sin = v[_QDOT], v[_W], v[_SW], v[_COS], v[_SIN]
    unlimited, u, error = _input(n, par, y, v)
    lower, upper = par[P_LOWER], par[P_UPPER]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            S[i, j] = coupling[i, j] * (sin[i] * cos[j] - cos[i] * sin[j])
            acc += S[i, j] * w[j]
        sw[i] = acc
    # pdot = -T^T (w * (S w)) - k q - D qdot + u - d0 f(q), the sums over i >= a.
    k, damping = par[P_K], par[P_DAMPING]
    load = par[P_D0] if disturbed else 0.0
    quadratic, direction = 0.0, 0.0
    for i in range(n - 1, -1, -1):
        quadratic += w[i] * sw[i]
        if kind == KIND_MOMENT:
            direction = 1.0
        elif kind == KIND_FORCE:
            direction += lengths[i] * sin[i]
        elif kind == KIND_GRAVITY:
            direction += arm[i] * cos[i]
        out[i] = qdot[i]
        out[n + i] = -quadratic - k * y[i] - damping * qdot[i] + u
        if load != 0.0 and kind != KIND_NONE:
            out[n + i] -= load * direction
    winding_up = (u >= upper and error > 0) or (u <= lower and error < 0)
    frozen = unlimited != u and winding_up
    out[2 * n] = 0.0 if frozen else error
    if not slopes:
        return 0.0, 0.0
    # d(quadratic)/d qdot = -T^T (diag(S w) + diag(w) S) T; feedback adds -Kv 1 1^T if free.
    free = 1.0 if unlimited == u else 0.0
    for i in range(n):
        for j in range(n):
            Q[i, j] = -S[i, j] * w[i]
        Q[i, i] -= sw[i]
    for i in range(n - 2, -1, -1):
        for j in range(n):
            Q[i, j] += Q[i + 1, j]
    for j in range(n - 2, -1, -1):
        for i in range(n):
            Q[i, j] += Q[i, j + 1]
    for i in range(n):
        for j in range(n):
            Q[i, j] -= par[P_KV] * free
        Q[i, i] -= damping
    return par[P_KI] * free, 0.0 if frozen else 1.0


@_compiled
def _lu_factor(A: Array, pivots: npt.NDArray[np.int64]) -> bool:
    """In place, partial pivoting; False if ``A`` is singular or not finite."""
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
            for j in range(k + 1, size):
                A[i, j] -= factor * A[k, j]
    return True


@_compiled
def _stage(
    n: int, c: float, LU: Array, pivots: npt.NDArray[np.int64], cM_Q: Array, cI_Jqq: Array,
    M: Array, g: float, integrating: float, r: Array, k: Array, z: Array,
) -> None:
    """``(I/(h gamma) - J) k = r``, p and x eliminated (``_batched._StageSolver``'s algebra).

    ``S k_q = r_p + (cM - Q) r_q + g r_x / c`` with ``S`` factored in ``LU``; then
    ``k_p = M ((cI - Jqq) k_q - r_q)`` and ``k_x = (r_x - w 1^T k_q) / c``.
    """
    rx = r[2 * n]
    for i in range(n):
        acc = r[n + i] + g * rx / c
        for j in range(n):
            acc += cM_Q[i, j] * r[j]
        k[i] = acc
    for i in range(n):  # forward and back substitution on the first n entries of k
        row = pivots[i]
        if row != i:
            k[i], k[row] = k[row], k[i]
    for i in range(n):
        acc = k[i]
        for j in range(i):
            acc -= LU[i, j] * k[j]
        k[i] = acc
    for i in range(n - 1, -1, -1):
        acc = k[i]
        for j in range(i + 1, n):
            acc -= LU[i, j] * k[j]
        k[i] = acc / LU[i, i]
    kq_sum = 0.0
    for i in range(n):
        acc = -r[i]
        for j in range(n):
            acc += cI_Jqq[i, j] * k[j]
        z[i] = acc
        kq_sum += k[i]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += M[i, j] * z[j]
        k[n + i] = acc
    k[2 * n] = (rx - integrating * kq_sum) / c


@_compiled
def _interpolate(
    nodes: Array, values: Array, count: int, s: float, out: Array
) -> None:
    """Lagrange polynomial through ``count`` points ``(nodes[i], values[i])``, at ``s``."""
    out[:] = 0.0
    for i in range(count):
        weight = 1.0
        for j in range(count):
            if j != i:
                weight *= (s - nodes[j]) / (nodes[i] - nodes[j])
        for r in range(out.size):
            out[r] += weight * values[i, r]


@_compiled
def _variant(
    n: int, coupling: Array, lengths: Array, arm: Array, par: Array, kind: int,
    grid: Array, size: int, duration: float, rtol: float, atol: float, max_step: float,
    first_step: float, bound: float, samples: Array, outputs: Array,
    counts: npt.NDArray[np.int64],
) -> float:
    """One variant from rest: ``samples`` (its rows, NaN-filled) and ``counts`` filled.

    Returns the time it diverged (joints beyond ``bound`` or a collapsed step size), or NaN.
    """
    N = 2 * n + 1
    onset = par[P_ONSET]
    f0, F, r, z = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    K1, K2, K3, K4 = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    y, trial, y_new = np.zeros(N), np.empty(N), np.empty(N)
    M, Q, L, S = np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n))
    M_scratch, Q_scratch = np.empty((n, n)), np.empty((n, n))
    cM_Q, cI_Jqq, LU = np.empty((n, n)), np.empty((n, n)), np.empty((n, n))
    J = np.empty((2 * n, n))  # d(qdot, pdot)/dq; the p and x columns are written out
    v = np.empty((_V_ROWS, n))
    pivots = np.zeros(n, dtype=np.int64)
    # The two accepted points before the current step and the step's ends: the samples' cubic.
    # It goes through y values only: a Hermite interpolant's f would multiply the tolerated
    # error of the fast mode by h * 7e4 (its rate, 1/s), spoiling the sampled p and u.
    history_t, history_y = np.zeros(2), np.zeros((2, N))
    history = 0
    nodes, values, point = np.empty(4), np.empty((4, N)), np.empty(N)
    t, h = 0.0, first_step
    samples[0, :] = y
    next_sample = 1
    steps, rejected, evaluations = 0, 0, 0
    on = t >= onset - 1e-12
    g, integrating = 0.0, 0.0
    jacobian_current = False
    last_rejected = False
    diverged_at = np.nan
    while True:
        stop = duration if on else onset
        step = min(h, stop - t)
        if not jacobian_current:  # f, M, Q at the step's start; the q columns by differences
            g, integrating = _rates(n, coupling, lengths, arm, par, kind, y, on, True, f0, M, Q,
                                    L, S, v)
            for j in range(n):
                delta = 1.5e-8 * max(abs(y[j]), 1e-3)
                trial[:] = y
                trial[j] += delta
                _rates(n, coupling, lengths, arm, par, kind, trial, on, False, F, M_scratch,
                       Q_scratch, L, S, v)
                for row in range(2 * n):
                    J[row, j] = (F[row] - f0[row]) / delta
            evaluations += n + 1
            jacobian_current = True
        c = 1.0 / (step * _GAMMA)
        for i in range(n):
            for j in range(n):
                cM_Q[i, j] = c * M[i, j] - Q[i, j]
                cI_Jqq[i, j] = (c if i == j else 0.0) - J[i, j]
        for i in range(n):
            for j in range(n):
                acc = -J[n + i, j] + integrating * g / c
                for m in range(n):
                    acc += cM_Q[i, m] * cI_Jqq[m, j]
                LU[i, j] = acc
        factored = _lu_factor(LU, pivots)
        norm = np.nan
        if factored:
            inv_h = 1.0 / step
            _stage(n, c, LU, pivots, cM_Q, cI_Jqq, M, g, integrating, f0, K1, z)
            for i in range(N):
                trial[i] = y[i] + _A21 * K1[i]
            _rates(n, coupling, lengths, arm, par, kind, trial, on, False, F, M_scratch,
                   Q_scratch, L, S, v)
            for i in range(N):
                r[i] = F[i] + _C21 * inv_h * K1[i]
            _stage(n, c, LU, pivots, cM_Q, cI_Jqq, M, g, integrating, r, K2, z)
            for i in range(N):
                trial[i] = y[i] + _A31 * K1[i] + _A32 * K2[i]
            _rates(n, coupling, lengths, arm, par, kind, trial, on, False, F, M_scratch,
                   Q_scratch, L, S, v)
            evaluations += 2
            for i in range(N):
                r[i] = F[i] + inv_h * (_C31 * K1[i] + _C32 * K2[i])
            _stage(n, c, LU, pivots, cM_Q, cI_Jqq, M, g, integrating, r, K3, z)
            for i in range(N):
                r[i] = F[i] + inv_h * (_C41 * K1[i] + _C42 * K2[i] + _C43 * K3[i])
            _stage(n, c, LU, pivots, cM_Q, cI_Jqq, M, g, integrating, r, K4, z)
            total, finite_state = 0.0, True
            for i in range(N):
                y_new[i] = y[i] + _M1 * K1[i] + _M2 * K2[i] + _M3 * K3[i] + _M4 * K4[i]
                error = _E1 * K1[i] + _E2 * K2[i] + _E3 * K3[i] + _E4 * K4[i]
                scale = atol + rtol * max(abs(y[i]), abs(y_new[i]))
                total += (error / scale) ** 2
                finite_state = finite_state and np.isfinite(y_new[i])
            norm = np.sqrt(total / N) if finite_state else np.nan
        finite = np.isfinite(norm)
        accept = finite and norm <= 1.0
        factor = 0.2  # a step that failed: shrink hard
        if finite:
            factor = min(max(0.9 * max(norm, 1e-10) ** (-1.0 / _ORDER), 0.2), 6.0)
        if last_rejected and factor > 1.0:
            factor = 1.0
        steps += 1
        last_rejected = not accept
        if accept:
            t_new = t + step
            # Samples due in this step, from the cubic through the last four points.
            while next_sample < size and grid[next_sample] <= t_new + 1e-12:
                for i in range(history):
                    nodes[i] = history_t[2 - history + i]
                    values[i, :] = history_y[2 - history + i]
                nodes[history], nodes[history + 1] = t, t_new
                values[history, :] = y
                values[history + 1, :] = y_new
                _interpolate(nodes, values, history + 2, grid[next_sample], point)
                samples[next_sample, :] = point
                next_sample += 1
            history_t[0], history_t[1] = history_t[1], t
            history_y[0, :] = history_y[1]
            history_y[1, :] = y
            history = min(history + 1, 2)
            # The next step's right-hand side: switched on if this step ended at the onset.
            on_next = t_new >= onset - 1e-12
            if on_next != on:  # the onset: a new transient, a kink not to interpolate over
                history = 0
                factor = 1e-4 / step
            y[:] = y_new
            t, on = t_new, on_next
            jacobian_current = False
        else:
            rejected += 1
        h = min(step * factor, max_step)
        worst = 0.0
        for j in range(n):
            worst = max(worst, abs(y[j]))
        if worst > bound or h < 1e-10 * max(duration, 1.0):  # runaway, or a collapsed step
            diverged_at = t
            break
        if t >= duration - 1e-12:
            break
    counts[C_STEPS], counts[C_REJECTED], counts[C_EVALUATIONS] = steps, rejected, evaluations
    if np.isnan(diverged_at):
        for i in range(size):
            if _velocities(n, coupling, samples[i], M_scratch, L, v):
                outputs[i, O_U] = _input(n, par, samples[i], v)[1]
                outputs[i, O_THETA_DOT] = v[_W, n - 1]
    return diverged_at


@_compiled
def integrate_variants(
    coupling: Array, lengths: Array, arm: Array, par: Array, kind: int, grids: Array,
    sizes: npt.NDArray[np.int64], duration: float, rtol: float, atol: float, max_step: float,
    first_step: float, bound: float, samples: Array, outputs: Array,
    counts: npt.NDArray[np.int64], diverged_at: Array,
) -> int:
    """Every variant of a chunk (first axis ``B``) from rest to ``duration``; returns ``B``.

    ``coupling`` (B, n, n), ``lengths`` and ``arm`` (B, n): each variant's chain; ``par``
    (B, ``PAR_SIZE``); ``grids`` (B, S) the sample times, ``sizes[b]`` of them valid. Fills
    ``samples`` (B, S, 2n + 1; NaN-filled by the caller), ``outputs`` (B, S, ``OUTPUTS_SIZE``),
    ``counts`` (B, ``COUNTS_SIZE``) and ``diverged_at`` (B; NaN for a variant that finished).
    """
    B, n = coupling.shape[0], coupling.shape[1]
    for b in range(B):
        diverged_at[b] = _variant(n, coupling[b], lengths[b], arm[b], par[b], kind, grids[b],
                                  sizes[b], duration, rtol, atol, max_step, first_step, bound,
                                  samples[b], outputs[b], counts[b])
    return int(B)


def warm() -> None:
    """Compile (once after a clone) or load ``integrate_variants`` now, not at first use.

    A tiny call with the argument types ``_batched`` passes, so no sweep pays it later.
    """
    B, n, size = 1, 1, 2
    samples = np.full((B, size, 2 * n + 1), np.nan)
    integrate_variants(
        np.ones((B, n, n)), np.ones((B, n)), np.ones((B, n)), np.ones((B, PAR_SIZE)),
        KIND_NONE, np.array([[0.0, 0.01]]), np.array([size], dtype=np.int64), 0.01, 1e-5,
        1e-8, 0.2, 1e-4, 100.0, samples, np.zeros((B, size, OUTPUTS_SIZE)),
        np.zeros((B, COUNTS_SIZE), dtype=np.int64), np.zeros(B))
