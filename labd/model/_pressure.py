"""Pressure mapping (1): three chamber pressures <-> bending moment ``u`` and plane ``phi``.

Three equal chambers sit at 120 degrees around the manipulator (Section 2.1, EQUATIONS.md
section 8). Chamber ``i`` pushes the bending vector along the unit vector ``e_i``:

    e_0 = (-1, 0),   e_1 = (1/2, sqrt(3)/2),   e_2 = (1/2, -sqrt(3)/2)

and with the moment-per-pressure calibration ``c`` the bending vector is
``b = c sum_i P_i e_i``. Its length and direction are (1.a) and (1.b):

    u   = |b| = c sqrt(P0^2 + P1^2 + P2^2 - P0 P1 - P1 P2 - P0 P2)            (1.a)
    phi = atan2(sqrt(3) (P1 - P2), P1 + P2 - 2 P0)                             (1.b)

The inverse is not unique: ``sum_i e_i = 0``, so adding the same pressure to every chamber
changes nothing. Because ``sum_i e_i e_i^T = (3/2) I``, ``P_i = (2/3) e_i . b / c`` is one
solution (the one with zero mean); subtracting its minimum gives the minimum-pressure
solution, which vents the chamber facing away from ``phi`` and pressurises the two adjacent
to it (the paper's ``P1 = m P2`` for intermediate planes). It is the least of all
non-negative solutions in every chamber at once.

Units: pressures in bar (gauge, as the regulators are calibrated), ``c`` in N m/bar, ``u``
in N m, ``phi`` in rad measured from chamber 1's and 2's bisector (the ``+x`` axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labd.model._chain import Matrix, Vector

_SQRT3 = math.sqrt(3.0)

#: Unit vectors of the chambers' pushes, shape (3, 2): rows e_0, e_1, e_2.
CHAMBER_DIRECTIONS: Matrix = np.array([[-1.0, 0.0], [0.5, _SQRT3 / 2], [0.5, -_SQRT3 / 2]])


@dataclass(frozen=True)
class BendingMoment:
    """The bending vector of (1) in polar form.

    Attributes:
        u: moment amplitude [N m], ``u >= 0`` (1.a).
        phi: bending-plane angle [rad] in ``(-pi, pi]`` (1.b); 0 when ``u == 0``.
    """

    u: float
    phi: float


@dataclass(frozen=True)
class PressureCommand:
    """Chamber pressures after the limits, and whether the limits changed them.

    Attributes:
        pressures_bar: ``(P0, P1, P2)`` [bar], shape (3,), each within its limits.
        clamped: True when the requested pressures had to be reduced to fit the limits.
    """

    pressures_bar: Vector
    clamped: bool


@dataclass(frozen=True)
class ChamberLimits:
    """Per-chamber upper pressure limits [bar]; the lower limit is 0 (a chamber vents).

    Attributes:
        max_bar: ``(P0max, P1max, P2max)`` [bar], each positive and finite.
    """

    max_bar: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.max_bar) != 3:
            raise ValueError(f"three chamber limits needed, got {len(self.max_bar)}")
        if not all(math.isfinite(p) and p > 0 for p in self.max_bar):
            raise ValueError(f"chamber limits must be positive and finite, got {self.max_bar}")

    @classmethod
    def uniform(cls, max_bar: float) -> ChamberLimits:
        """Build limits that are the same on every chamber."""
        return cls((max_bar, max_bar, max_bar))


def _check_calibration(c: float) -> None:
    if not (math.isfinite(c) and c > 0):
        raise ValueError(f"moment-per-pressure calibration c must be positive, got {c}")


def bending_vector(pressures_bar: Vector, c: float) -> Vector:
    """``b = c sum_i P_i e_i`` [N m], shape (2,), from pressures ``(P0, P1, P2)`` [bar]."""
    _check_calibration(c)
    p = np.asarray(pressures_bar, dtype=np.float64).reshape(3)
    return np.asarray(c * (p @ CHAMBER_DIRECTIONS), dtype=np.float64)


def bending_moment(pressures_bar: Vector, c: float) -> BendingMoment:
    """(1): moment amplitude ``u`` [N m] and plane ``phi`` [rad] from ``(P0, P1, P2)`` [bar]."""
    bx, by = bending_vector(pressures_bar, c)
    u = math.hypot(bx, by)
    return BendingMoment(u=u, phi=math.atan2(by, bx) if u > 0 else 0.0)


def chamber_pressures(u: float, phi: float, c: float) -> Vector:
    """Inverse of (1) with the minimum-pressure choice: ``(P0, P1, P2)`` [bar], shape (3,).

    ``u`` [N m] is the moment amplitude, ``phi`` [rad] the bending plane, ``c`` [N m/bar]
    the calibration. One chamber is vented (exactly 0) and none is negative. A negative
    ``u`` bends towards ``phi + pi`` (the controller's moment may change sign transiently).
    """
    return np.array(_chamber_pressures(u, phi, c))


def _chamber_pressures(u: float, phi: float, c: float) -> tuple[float, float, float]:
    # On three floats, not arrays: the loop calls it every tick, when numpy's many small
    # calls cost most (its caches cold after other processes ran).
    _check_calibration(c)
    if not (math.isfinite(u) and math.isfinite(phi)):
        raise ValueError(f"u and phi must be finite, got u = {u}, phi = {phi}")
    bx, by = (u / c) * math.cos(phi), (u / c) * math.sin(phi)
    # (2/3) e_i . b: the zero-mean solution.
    z0 = (2.0 / 3.0) * -bx
    z1 = (2.0 / 3.0) * (0.5 * bx + (_SQRT3 / 2) * by)
    z2 = (2.0 / 3.0) * (0.5 * bx - (_SQRT3 / 2) * by)
    low = min(z0, z1, z2)
    # The vented chamber is exactly 0 (z - z), not a rounding residue of order 1e-17.
    return z0 - low, z1 - low, z2 - low


def limit_pressures(pressures_bar: Vector, limits: ChamberLimits) -> PressureCommand:
    """Fit ``(P0, P1, P2)`` [bar] into ``0 <= P_i <= max_i``, keeping the bending plane.

    Negative pressures become 0. If a chamber exceeds its limit, all three are scaled by the
    same factor: the bending vector shrinks but keeps its direction ``phi``, so saturation
    weakens the moment instead of turning the robot. Non-finite input raises ValueError.
    """
    p = np.asarray(pressures_bar, dtype=np.float64).reshape(3)
    return _limit_pressures(float(p[0]), float(p[1]), float(p[2]), limits)


def _limit_pressures(p0: float, p1: float, p2: float, limits: ChamberLimits) -> PressureCommand:
    pressures, clamped = _limited(p0, p1, p2, limits)
    return PressureCommand(pressures_bar=np.array(pressures), clamped=clamped)


def _limited(p0: float, p1: float, p2: float,
             limits: ChamberLimits) -> tuple[tuple[float, float, float], bool]:
    if not (math.isfinite(p0) and math.isfinite(p1) and math.isfinite(p2)):
        raise ValueError(f"pressures must be finite, got {np.array([p0, p1, p2])}")
    clamped = p0 < 0 or p1 < 0 or p2 < 0
    p0, p1, p2 = max(p0, 0.0), max(p1, 0.0), max(p2, 0.0)
    m0, m1, m2 = limits.max_bar
    ratios = [m / p for p, m in ((p0, m0), (p1, m1), (p2, m2)) if p > m]
    if ratios:
        clamped = True
        scale = min(ratios)
        # The scaled chamber lands on its limit, not 1 ulp above.
        p0, p1, p2 = min(p0 * scale, m0), min(p1 * scale, m1), min(p2 * scale, m2)
    return (p0, p1, p2), clamped


def pressures_for_moment(u: float, phi: float, c: float, limits: ChamberLimits) -> PressureCommand:
    """Tick step 4: the minimum-pressure inverse of (1), then the chamber limits."""
    return _limit_pressures(*_chamber_pressures(u, phi, c), limits)


def limited_pressures_for_moment(
    u: float, phi: float, c: float, limits: ChamberLimits
) -> tuple[tuple[float, float, float], bool]:
    """``pressures_for_moment`` on floats: ``((P0, P1, P2), clamped)``, for the loop's tick."""
    return _limited(*_chamber_pressures(u, phi, c), limits)


def planar_moment_of(p0: float, p1: float, p2: float, c: float, plane_rad: float) -> float:
    """``planar_moment`` on three floats (the loop's tick: no numpy)."""
    _check_calibration(c)
    bx = c * (-p0 + 0.5 * p1 + 0.5 * p2)
    by = c * ((_SQRT3 / 2) * p1 - (_SQRT3 / 2) * p2)
    return bx * math.cos(plane_rad) + by * math.sin(plane_rad)


def planar_moment(pressures_bar: Vector, c: float, plane_rad: float) -> float:
    """Component [N m] of the bending vector along the plane ``plane_rad`` of a planar model.

    The rigid-link plant bends in one plane; the part of ``b`` across that plane is dropped.
    Negative when the chambers bend the robot the other way.
    """
    p = np.asarray(pressures_bar, dtype=np.float64).reshape(3)
    return planar_moment_of(float(p[0]), float(p[1]), float(p[2]), c, plane_rad)
