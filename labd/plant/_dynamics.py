"""Port-Hamiltonian dynamics (2) of the chain, and the stiff integrator that steps them.

    qdot = M(q)^-1 p
    pdot = -dH/dq - D qdot + G u - d(q, t)

The light tip link makes the system stiff: its local mode decays in well under a
millisecond (faster still under velocity feedback) while the closed loop evolves over
seconds. An explicit method is held to the fast scale by stability; labd uses the two-stage
Rosenbrock-W method ROS2 of Verwer et al. (1999), L-stable and second order with any
Jacobian approximation, so it can step at the slow scale. The approximation keeps only
the stiff terms: stiffness ``K`` and damping ``D`` through a frozen ``M``; any extra states
(a controller's integrators) are treated explicitly. That lets each stage be solved as
one n x n system instead of a full one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from labd.model import Chain, Disturbance, Matrix, Vector, mass_matrix, velocity_quadratic

#: ROS2's gamma = 1 + 1/sqrt(2): the L-stable choice.
_GAMMA = 1.0 + 1.0 / np.sqrt(2.0)


@dataclass(frozen=True)
class Derivative:
    """``(qdot, pdot)`` at one state, with the mass matrix that produced them."""

    qdot: Vector
    pdot: Vector
    M: Matrix


def derivative(
    chain: Chain, q: Vector, p: Vector, u: float, disturbance: Disturbance, t: float
) -> Derivative:
    """Right-hand side of (2) for input ``u`` [N m] at time ``t`` [s]."""
    M = mass_matrix(chain, q)
    qdot: Vector = np.linalg.solve(M, p).astype(np.float64)
    dH_dq = -velocity_quadratic(chain, q, qdot) + chain.stiffness * q
    pdot = -dH_dq - chain.damping * qdot + u - disturbance.vector(chain, q, t)
    return Derivative(qdot=qdot, pdot=pdot, M=M)


class StiffRate(NamedTuple):
    """``ydot`` at a state, with the stiff part of its Jacobian: ``M``, ``K`` and ``D``."""

    ydot: Vector
    M: Matrix
    K: Matrix
    D: Matrix


#: ``rhs(t, y) -> StiffRate`` for ``y = [q, p, extra...]``.
StateRate = Callable[[float, Vector], StiffRate]


def ros2_step(rhs: StateRate, y: Vector, t: float, h: float, n: int) -> Vector:
    """One ROS2 step of length ``h`` [s] for ``y = [q (n), p (n), extra...]``.

    ``W k1 = F(y)``; ``W k2 = F(y + h k1) - 2 k1``; ``y+ = y + h (3/2 k1 + 1/2 k2)`` with
    ``W = I - gamma h J``, ``J = [[0, M^-1], [-K, -D M^-1]]`` on (q, p) and 0 elsewhere.
    Eliminating the q block: ``(M + gamma h D + (gamma h)^2 K) c = r_p - gamma h K r_q``,
    then ``k_p = M c`` and ``k_q = r_q + gamma h c``.
    """
    gh = _GAMMA * h
    f0, M, K, D = rhs(t, y)
    A_inv = np.linalg.inv(M + gh * D + gh * gh * K)
    ghK = gh * K

    def solve_w(r: Vector) -> Vector:
        c = A_inv @ (r[n : 2 * n] - ghK @ r[:n])
        out = r.copy()
        out[:n] = r[:n] + gh * c
        out[n : 2 * n] = M @ c
        return out

    k1 = solve_w(f0)
    f1 = rhs(t + h, y + h * k1).ydot
    k2 = solve_w(f1 - 2.0 * k1)
    return y + h * (1.5 * k1 + 0.5 * k2)
