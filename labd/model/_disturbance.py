"""Disturbances ``d = d0 f(q)`` (Assumption 5, (4)) and the attainable equilibrium (21).

A disturbance enters the dynamics (2) as ``pdot = ... - d``; ``d`` is the gradient of the
disturbance's potential, so ``f(q)`` is that gradient per unit of ``d0``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.optimize import fsolve

from labd.core import disturbance_value_problem
from labd.model._chain import Chain, Vector

DisturbanceKind = Literal["none", "tip_moment", "tip_force", "gravity"]
Mounting = Literal["up", "down"]
DISTURBANCE_KINDS: tuple[str, ...] = ("none", "tip_moment", "tip_force", "gravity")



def tip_moment_direction(chain: Chain, q: Vector) -> Vector:
    """``f = 1``: a moment at the tip acts on every joint equally (matched: ``d`` in span G)."""
    return np.ones(chain.n)


def tip_force_direction(chain: Chain, q: Vector) -> Vector:
    """(4): ``f_i = sum_{k>=i} l_k sin(phi_k)``, a tip force along the straight axis ``y``.

    ``d = P f`` is the gradient of ``-P y_tip``: ``P < 0`` pushes the tip towards the base
    (a tip mass with the robot pointing up), which bends a bent robot further.
    """
    T = chain.lower_ones
    result: Vector = T.T @ (chain.lengths * np.sin(T @ q))
    return result


def gravity_direction(chain: Chain, q: Vector) -> Vector:
    """Gravity across the straight axis (robot horizontal at rest, Fig. 4), per unit g.

    ``V_g = g sum_k m_k x_k`` with ``x_k`` the height of mass k, so
    ``f_i = sum_{j>=i} (sum_{k>=j} m_k a[k,j]) cos(phi_j)``. With ``d0 = +g`` gravity pulls
    against the bending direction ("up" mounting); ``d0 = -g`` pulls along it ("down").
    A tip mass on the chain adds its weight.
    """
    moment_arm = chain.gravity_arm  # sum_k m_k a[k, j]
    T = chain.lower_ones
    result: Vector = T.T @ (moment_arm * np.cos(T @ q))
    return result


@dataclass(frozen=True)
class Disturbance:
    """A disturbance ``d(q) = d0 f(q)`` that switches on at ``onset_s``.

    ``value`` is the paper's parameter: the tip moment ``d`` [N m], the tip force ``P`` [N]
    along ``y``, or for gravity the (amplified) acceleration [m/s^2]; for gravity the sign of
    ``d0`` comes from ``mounting`` and ``value`` must be non-negative.
    """

    kind: DisturbanceKind = "none"
    value: float = 0.0
    onset_s: float = 0.0
    mounting: Mounting = "up"

    def __post_init__(self) -> None:
        if self.kind not in DISTURBANCE_KINDS:
            raise ValueError(f"unknown disturbance kind {self.kind!r}")
        if not np.isfinite(self.onset_s):
            raise ValueError("disturbance onset must be finite")
        problem = disturbance_value_problem(self.kind, self.value)
        if problem is not None:
            raise ValueError(problem)

    @property
    def d0(self) -> float:
        """The scalar parameter ``d0`` of ``d = d0 f``."""
        if self.kind == "none":
            return 0.0
        if self.kind == "gravity":
            return self.value if self.mounting == "up" else -self.value
        return self.value

    def direction(self, chain: Chain, q: Vector) -> Vector:
        """``f(q)``, shape (n,)."""
        if self.kind == "tip_moment":
            return tip_moment_direction(chain, q)
        if self.kind == "tip_force":
            return tip_force_direction(chain, q)
        if self.kind == "gravity":
            return gravity_direction(chain, q)
        return np.zeros(chain.n)

    def active(self, t: float) -> bool:
        """Whether the disturbance acts at time ``t`` [s]."""
        return self.kind != "none" and t >= self.onset_s

    def vector(self, chain: Chain, q: Vector, t: float) -> Vector:
        """``d(q, t)``, the generalised disturbance force at time t, shape (n,)."""
        if not self.active(t):
            return np.zeros(chain.n)
        return self.d0 * self.direction(chain, q)


@dataclass(frozen=True)
class Equilibrium:
    """An attainable equilibrium (21): joint angles ``q`` and the input ``u`` that holds them."""

    q: Vector
    u: float


def attainable_equilibrium(
    chain: Chain, theta: float, d0: float, direction: Disturbance | None = None
) -> Equilibrium:
    """Solve (21) for the shape with tip rotation ``theta`` under ``d = d0 f(q)``.

    At rest ``k q = G u - d(q)``: all joints share ``u``, so ``q_i - q_j = (d_j - d_i)/k``,
    and ``u`` is fixed by ``sum q = theta``. ``direction`` supplies ``f`` (its own value is
    ignored; ``d0`` is used); with none, or a matched one, the answer is constant curvature.
    """
    n, k = chain.n, chain.stiffness
    q_cc = np.full(n, theta / n)
    if direction is None or direction.kind in ("none", "tip_moment"):
        return Equilibrium(q=q_cc, u=k * theta / n + d0)

    def residual(q: Vector) -> Vector:
        d = d0 * direction.direction(chain, q)
        u = (k * theta + d.sum()) / n
        return np.asarray(k * q - (u - d), dtype=np.float64)

    q_star, _info, ier, message = fsolve(residual, q_cc, full_output=True, xtol=1e-12)
    if ier != 1:
        raise ValueError(f"no attainable equilibrium found for theta = {theta}: {message}")
    q_star = np.asarray(q_star, dtype=np.float64)
    d = d0 * direction.direction(chain, q_star)
    return Equilibrium(q=q_star, u=float((k * theta + d.sum()) / n))
