"""Immersion-and-Invariance disturbance estimators (5) and (9), as pure functions of a state.

Both need the full state (q, p) and a model of the plant (the controller's own ``Chain``,
which may differ from the real plant: that is the stiffness and damping mismatch). The
estimator state is ``r``; the estimate is ``beta(q, p) + r``.
"""

from __future__ import annotations

import numpy as np

from labd.model import Chain, Disturbance, Vector, hamiltonian_gradient_q, mass_matrix


def unforced_momentum_rate(chain: Chain, q: Vector, p: Vector, u: float) -> Vector:
    """``-dH/dq - D qdot + G u``: what ``pdot`` would be without the disturbance."""
    qdot = np.linalg.solve(mass_matrix(chain, q), p)
    return -hamiltonian_gradient_q(chain, q, p) - chain.damping * qdot + u


class StructuredEstimator:
    """(5): scalar ``d0`` with known direction ``f(q)``; state ``r``, shape (1,).

    ``d0~ = -alpha p^T f + r``, ``r' = alpha f^T (-dH/dq - D qdot + G u - d0~ f)``. The error
    obeys ``z' = -alpha |f|^2 z - alpha p^T fdot``: it converges at the rate ``alpha |f|^2``.
    """

    size = 1

    def __init__(self, chain: Chain, direction: Disturbance, alpha: float) -> None:
        self.chain = chain
        self.direction = direction
        self.alpha = alpha

    def initial_state(self, q: Vector, p: Vector, initial: float = 0.0) -> Vector:
        """``r`` that makes the estimate start at ``initial``."""
        f = self.direction.direction(self.chain, q)
        return np.array([initial + self.alpha * float(p @ f)])

    def estimate(self, r: Vector, q: Vector, p: Vector) -> float:
        """``d0~``."""
        f = self.direction.direction(self.chain, q)
        return -self.alpha * float(p @ f) + float(r[0])

    def disturbance(self, r: Vector, q: Vector, p: Vector) -> Vector:
        """``d~ = d0~ f(q)``, shape (n,)."""
        return self.estimate(r, q, p) * self.direction.direction(self.chain, q)

    def rate(self, r: Vector, q: Vector, p: Vector, u: float) -> Vector:
        """``r'`` with the applied input ``u``."""
        f = self.direction.direction(self.chain, q)
        residual = unforced_momentum_rate(self.chain, q, p, u) - self.estimate(r, q, p) * f
        return np.array([self.alpha * float(f @ residual)])


class UnstructuredEstimator:
    """(9) with ``f = I``: a vector estimate of the whole disturbance; state ``r``, shape (n,).

    ``d~ = -alpha p + r``, ``r' = alpha (-dH/dq - D qdot + G u - d~)``, error ``z' = -alpha z
    - ddot``: rate ``alpha`` whatever the direction. A structured ``d0`` is read off by least
    squares on a known ``f``: ``d0 = f^T d~ / f^T f``.
    """

    def __init__(self, chain: Chain, alpha: float, direction: Disturbance | None = None) -> None:
        self.chain = chain
        self.alpha = alpha
        self.direction = direction
        self.size = chain.n

    def initial_state(self, q: Vector, p: Vector, initial: Vector | None = None) -> Vector:
        """``r`` that makes the estimate start at ``initial`` (zeros by default)."""
        start = np.zeros(self.chain.n) if initial is None else initial
        return np.asarray(start + self.alpha * p, dtype=np.float64)

    def disturbance(self, r: Vector, q: Vector, p: Vector) -> Vector:
        """``d~``, shape (n,)."""
        return np.asarray(-self.alpha * p + r, dtype=np.float64)

    def estimate(self, r: Vector, q: Vector, p: Vector) -> float:
        """The scalar ``d0`` by least squares on the known direction, or ``G+ d~`` without one."""
        d_hat = self.disturbance(r, q, p)
        if self.direction is None or self.direction.kind == "none":
            return float(d_hat.mean())
        f = self.direction.direction(self.chain, q)
        ff = float(f @ f)
        return float(f @ d_hat) / ff if ff > 1e-12 else float(d_hat.mean())

    def rate(self, r: Vector, q: Vector, p: Vector, u: float) -> Vector:
        """``r'`` with the applied input ``u``."""
        residual = unforced_momentum_rate(self.chain, q, p, u) - self.disturbance(r, q, p)
        return np.asarray(self.alpha * residual, dtype=np.float64)
