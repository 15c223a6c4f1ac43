"""The paper's stability conditions for a set of gains, each with an explanation.

Proposition 2 (matched disturbances, law (10)+(26)):  kv > 0 and alpha > (1 + kv) / (4 kv).
Proposition 3 (unmatched):  alpha > (1 + D0 km) / (4 D0 km), and the equilibrium is a strict
minimiser if n (k/km)^(n-1) (kp + gamma) > 0  (25).
Corollary 1 / (35) (law (29), mT << 1):  (2 D0 - D1)/D2 + 1/6 < alpha < (2 D0 + D1)/D2 + 1/6
with D1 = 2 sqrt(D0^2 - D2 (4 D0 + 3/km) / 12), D2 = 6 k2 mT, real only if
D0 > k2 mT + 3 sqrt(k2 mT / km). The propositions also assume slowly varying disturbances
(e.g. D0 |qdot|^2 > km |ddot|^2); those cannot be checked from gains and are stated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class StabilityCheck:
    """One condition: its name, whether it holds, and why in words."""

    condition: str
    holds: bool
    explanation: str


def check_stability(
    kind: str,
    *,
    k: float,
    D0: float,
    n: int,
    kv: float = 0.0,
    kp: float = 0.0,
    km: float = 1.0,
    alpha: float = 0.0,
    gamma: float = 0.0,
    mT: float | None = None,
    k2: float = 0.6,
) -> list[StabilityCheck]:
    """Evaluate the conditions that apply to the law ``kind`` (energy_shaping, compact, pid).

    ``mT`` [kg] and the bound ``k2`` (|p| <= k2 mT |qdot|) enter Corollary 1 only; the paper
    quotes ``1 < alpha < 21`` for its prototype with k2 = 0.6, mT = 0.0015 kg.
    """
    if kind == "pid":
        return [StabilityCheck(
            "none", True, "the paper states no stability condition for the baseline PID")]
    checks: list[StabilityCheck] = []
    if kind == "energy_shaping":
        bound = (1 + kv) / (4 * kv) if kv > 0 else math.inf
        checks.append(StabilityCheck(
            "Proposition 2 (matched)", kv > 0 and alpha > bound,
            f"needs kv > 0 and alpha > (1 + kv)/(4 kv) = {bound:.4g}; kv = {kv:g}, alpha = "
            f"{alpha:g} (assumes D0 |qdot|^2 > km |ddot|^2: slowly varying disturbance)",
        ))
        dk = D0 * km
        bound3 = (1 + dk) / (4 * dk) if dk > 0 else math.inf
        checks.append(StabilityCheck(
            "Proposition 3 (unmatched)", alpha > bound3,
            f"needs alpha > (1 + D0 km)/(4 D0 km) = {bound3:.4g}; alpha = {alpha:g} "
            "(assumes kv |G^T qdot|^2 > km^2 |ddot|^2)",
        ))
        minimiser = n * (k / km) ** (n - 1) * (kp + gamma)
        checks.append(StabilityCheck(
            "(25) strict minimiser", minimiser > 0,
            f"n (k/km)^(n-1) (kp + gamma) = {minimiser:.4g} must be > 0",
        ))
        return checks
    if kind == "compact":
        if mT is None:
            return [StabilityCheck("Corollary 1 / (35)", False,
                                   "needs the manipulator mass mT to evaluate")]
        c = k2 * mT
        real_bound = c + 3 * math.sqrt(c / km)
        D2 = 6 * c
        radicand = D0**2 - D2 * (4 * D0 + 3 / km) / 12
        if real_bound >= D0 or radicand < 0:
            checks.append(StabilityCheck(
                "Corollary 1 / (35)", False,
                f"(35) has no real solutions: needs D0 > k2 mT + 3 sqrt(k2 mT / km) = "
                f"{real_bound:.4g}, D0 = {D0:g}",
            ))
            return checks
        D1 = 2 * math.sqrt(radicand)
        low, high = (2 * D0 - D1) / D2 + 1 / 6, (2 * D0 + D1) / D2 + 1 / 6
        checks.append(StabilityCheck(
            "Corollary 1 / (35)", low < alpha < high,
            f"needs {low:.4g} < alpha < {high:.4g} (k2 = {k2:g}, mT = {mT:g} kg); "
            f"alpha = {alpha:g}",
        ))
        checks.append(StabilityCheck(
            "damping injection", kv > 0, f"kv = {kv:g} must be > 0 for the damping term (16)"))
        return checks
    raise ValueError(f"unknown controller kind {kind!r}")
