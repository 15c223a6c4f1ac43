"""The paper's stability conditions for a set of gains, each with an explanation.

Proposition 2 (matched disturbances, law (10)+(26)):  kv > 0 and alpha > (1 + kv) / (4 kv).
Proposition 3 (unmatched):  alpha > (1 + D0 km) / (4 D0 km), and the equilibrium is a strict
minimiser if n (k/km)^(n-1) (kp + gamma) > 0  (25).
Corollary 1 / (35) (law (29), mT << 1):  (2 D0 - D1)/D2 + 1/6 < alpha < (2 D0 + D1)/D2 + 1/6
with D1 = 2 sqrt(D0^2 - D2 (4 D0 + 3/km) / 12), D2 = 6 k2 mT, real only if
D0 > k2 mT + 3 sqrt(k2 mT / km). The propositions also assume slowly varying disturbances
(e.g. D0 |qdot|^2 > km |ddot|^2); those cannot be checked from gains and are stated.

Units. The conditions add pure numbers to dimensional gains (the 1 in ``1 + kv``), so they hold
in one unit system only. The paper evaluates them in its experiment's: moments in N mm (u, k,
kp, kv, gamma, D0: N mm, N mm/rad, N mm s/rad), mass in kg, time in s; its quoted
``1 < alpha < 21`` for the prototype holds only so. labd's gains and profiles are SI, so
:func:`check_stability` takes SI and converts every moment-carrying quantity by
:data:`N_MM_PER_N_M` before evaluating anything; the explanations quote the paper's units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Moments in the paper's conditions are in N mm; labd's are in N m.
N_MM_PER_N_M = 1e3


@dataclass(frozen=True)
class StabilityCheck:
    """One condition: its name, whether it holds, and why in words."""

    condition: str
    holds: bool
    explanation: str


@dataclass(frozen=True)
class PaperGains:
    """A law's parameters in the paper's units (N mm, s, kg), converted from SI."""

    k: float  # N mm/rad
    D0: float  # N mm s/rad
    kv: float  # N mm s/rad
    kp: float  # N mm/rad
    gamma: float  # N mm/rad
    km: float  # pure number
    alpha: float  # 1/s

    @classmethod
    def from_si(cls, *, k: float, D0: float, kv: float, kp: float, gamma: float, km: float,
                alpha: float) -> PaperGains:
        """Gains given in N m, N m/rad, N m s/rad (labd's), converted."""
        return cls(k=k * N_MM_PER_N_M, D0=D0 * N_MM_PER_N_M, kv=kv * N_MM_PER_N_M,
                   kp=kp * N_MM_PER_N_M, gamma=gamma * N_MM_PER_N_M, km=km, alpha=alpha)


def proposition_2_bound(kv: float) -> float:
    """Proposition 2's least alpha [1/s] for ``kv`` in N mm s/rad (inf unless kv > 0)."""
    return (1 + kv) / (4 * kv) if kv > 0 else math.inf


def proposition_3_bound(D0: float, km: float) -> float:
    """Proposition 3's least alpha [1/s] for ``D0`` in N mm s/rad (inf unless D0 km > 0)."""
    dk = D0 * km
    return (1 + dk) / (4 * dk) if dk > 0 else math.inf


def corollary_1_window(D0: float, km: float, mT: float, k2: float) -> tuple[float, float] | None:
    """(35)'s open interval for alpha [1/s], ``D0`` in N mm s/rad, ``mT`` in kg; None if empty."""
    c = k2 * mT
    D2 = 6 * c
    radicand = D0**2 - D2 * (4 * D0 + 3 / km) / 12
    if c + 3 * math.sqrt(c / km) >= D0 or radicand < 0:
        return None
    D1 = 2 * math.sqrt(radicand)
    return (2 * D0 - D1) / D2 + 1 / 6, (2 * D0 + D1) / D2 + 1 / 6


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

    Every argument is SI as labd's gains are: ``k`` [N m/rad], ``D0`` and ``kv`` [N m s/rad],
    ``kp`` and ``gamma`` [N m/rad], ``alpha`` [1/s], ``mT`` [kg]; they are converted to the
    paper's units (module docstring) first. ``mT`` and the bound ``k2`` (|p| <= k2 mT |qdot|,
    in the paper's units) enter Corollary 1 only; the paper quotes ``1 < alpha < 21`` for its
    prototype with k2 = 0.6, mT = 0.0015 kg.
    """
    if kind == "pid":
        return [StabilityCheck(
            "none", True, "the paper states no stability condition for the baseline PID")]
    g = PaperGains.from_si(k=k, D0=D0, kv=kv, kp=kp, gamma=gamma, km=km, alpha=alpha)
    units = "in the paper's units: N mm, s, kg"
    checks: list[StabilityCheck] = []
    if kind == "energy_shaping":
        bound = proposition_2_bound(g.kv)
        checks.append(StabilityCheck(
            "Proposition 2 (matched)", g.kv > 0 and g.alpha > bound,
            f"needs kv > 0 and alpha > (1 + kv)/(4 kv) = {bound:.4g} 1/s; kv = {g.kv:g} "
            f"N mm s/rad, alpha = {g.alpha:g} 1/s ({units}; assumes D0 |qdot|^2 > km |ddot|^2: "
            "slowly varying disturbance)",
        ))
        bound3 = proposition_3_bound(g.D0, g.km)
        checks.append(StabilityCheck(
            "Proposition 3 (unmatched)", g.alpha > bound3,
            f"needs alpha > (1 + D0 km)/(4 D0 km) = {bound3:.4g} 1/s; D0 = {g.D0:g} N mm s/rad, "
            f"km = {g.km:g}, alpha = {g.alpha:g} 1/s ({units}; assumes "
            "kv |G^T qdot|^2 > km^2 |ddot|^2)",
        ))
        minimiser = n * (g.k / g.km) ** (n - 1) * (g.kp + g.gamma)
        checks.append(StabilityCheck(
            "(25) strict minimiser", minimiser > 0,
            f"n (k/km)^(n-1) (kp + gamma) = {minimiser:.4g} must be > 0 ({units})",
        ))
        return checks
    if kind == "compact":
        if mT is None:
            return [StabilityCheck("Corollary 1 / (35)", False,
                                   "needs the manipulator mass mT to evaluate")]
        window = corollary_1_window(g.D0, g.km, mT, k2)
        if window is None:
            c = k2 * mT
            checks.append(StabilityCheck(
                "Corollary 1 / (35)", False,
                f"(35) has no real solutions: needs D0 > k2 mT + 3 sqrt(k2 mT / km) = "
                f"{c + 3 * math.sqrt(c / g.km):.4g} N mm s/rad, D0 = {g.D0:g} N mm s/rad "
                f"({units})",
            ))
            return checks
        low, high = window
        checks.append(StabilityCheck(
            "Corollary 1 / (35)", low < g.alpha < high,
            f"needs {low:.4g} < alpha < {high:.4g} 1/s (D0 = {g.D0:g} N mm s/rad, km = "
            f"{g.km:g}, k2 = {k2:g}, mT = {mT:g} kg; {units}); alpha = {g.alpha:g} 1/s",
        ))
        checks.append(StabilityCheck(
            "damping injection", g.kv > 0,
            f"kv = {g.kv:g} N mm s/rad must be > 0 for the damping term (16)"))
        return checks
    raise ValueError(f"unknown controller kind {kind!r}")
