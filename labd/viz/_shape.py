"""Which shape the 3D view draws, and the geometry it draws it with.

Shape (EQUATIONS.md sections 1, 3 and (21)). On a simulated profile the snapshot carries the
plant's joint angles ``q`` and the view draws them. On the bench only the tip is measured, so the
shape is reconstructed from the tip angle ``theta`` and the live disturbance estimate: at rest
``k q = G u - d(q)`` with ``d = d0 f(q)``, so ``q_i - q_j = (d_j - d_i) / k`` (21) and
``sum q = theta``. The estimate is read as the parameter ``d0`` of a known direction ``f``:

- ``estimate_kind == "d0"`` (law (10)+(26)): the estimate is ``d0`` itself.
- ``estimate_kind == "mean"`` (compact law (29)): the estimate is ``xi = G+ d = d0 mean(f(q))``,
  so ``d0 = xi / mean(f(q))``. With the plant's ``q`` this is a division; on the bench ``q`` is
  unknown too and the pair is solved together (:func:`mean_estimate_equilibrium`).
- anything else (none, the PID's integral term): no disturbance is read; constant curvature.

A matched direction (tip moment: ``f = 1``) or no direction keeps constant curvature (CC,
``q_i = theta / n``) whatever the estimate. The direction ``f`` is the snapshot's
``disturbance`` kind when it names one, else the view's assumed kind (on a real rig the daemon
reports ``"none"``; a bench that expects a tip mass assumes ``"tip_force"``). Where ``mean(f)``
is too small to divide by (a tip force on a nearly straight robot: ``f -> 0``), ``d0`` is not
read out and the shape is CC.

The estimated tip force (kind ``"tip_force"``) is ``P = d0`` [N] along the straight axis ``y``:
``d = P f`` is the gradient of ``-P y_tip``, so ``P < 0`` pushes the tip towards the base.

Geometry. The chain's bending plane is the model's ``x``-``y`` plane (``y`` the straight axis);
the view puts it in a frame rotated by ``phi`` about the world ``z`` (up, the straight axis), with
the chain in the frame's local ``x``-``z`` plane: model ``(x, y)`` [m] -> local ``(x, 0, y)``
[mm]. The tip direction ``(sin theta, 0, cos theta)`` in that frame is the coil axis
``(sin theta cos phi, sin theta sin phi, cos theta)`` of ``labd.model.quat_from_bending``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from scipy.optimize import fsolve

from labd.model import (
    Chain,
    Disturbance,
    DisturbanceKind,
    Matrix,
    Vector,
    attainable_equilibrium,
    joint_positions,
)

ShapeSource = Literal["plant", "equilibrium", "constant_curvature"]

#: Millimetres per metre: the view's world unit is the millimetre.
MM_PER_M = 1000.0

#: ``|mean f|`` below this fraction of its reference size is not divided by (see module doc).
MIN_MEAN_DIRECTION_FRACTION = 0.02

_KINDS: tuple[str, ...] = get_args(DisturbanceKind)


@dataclass(frozen=True)
class Shape:
    """The joint angles the view draws and what they were read from.

    Attributes:
        q: joint angles [rad], shape (n,).
        source: ``"plant"`` (the simulated plant's q), ``"equilibrium"`` ((21) with the
            estimate) or ``"constant_curvature"`` (``q_i = theta / n``).
        kind: the disturbance direction ``f`` the estimate was read against.
        d0: the estimate as the parameter ``d0`` of ``d = d0 f`` (``None``: not read).
    """

    q: Vector
    source: ShapeSource
    kind: DisturbanceKind
    d0: float | None

    @property
    def tip_force_n(self) -> float | None:
        """``P`` [N] along the straight axis when the disturbance is a tip force, else ``None``."""
        return self.d0 if self.kind == "tip_force" else None


def disturbance_kind(name: str | None, assumed: DisturbanceKind = "none") -> DisturbanceKind:
    """The direction to read estimates against: ``name`` if it is a known kind but "none"."""
    if name is not None and name != "none" and name in _KINDS:
        return name  # type: ignore[return-value]  # checked against DisturbanceKind's members
    return assumed


def constant_curvature(chain: Chain, theta: float) -> Vector:
    """``q_i = theta / n``: the CC shape with tip rotation ``theta`` [rad], shape (n,)."""
    return np.full(chain.n, theta / chain.n)


def _direction(kind: DisturbanceKind) -> Disturbance:
    return Disturbance(kind=kind)  # its value is unused: only f(q) is asked of it


def _mean_reference(chain: Chain, direction: Disturbance) -> float:
    # The size mean(f) reaches on CC bends of 0 and pi/2: tip force peaks bent, gravity straight.
    return max(
        abs(float(np.mean(direction.direction(chain, constant_curvature(chain, theta)))))
        for theta in (0.0, math.pi / 2)
    )


def mean_estimate_equilibrium(
    chain: Chain, theta: float, xi: float, kind: DisturbanceKind
) -> tuple[Vector, float] | None:
    """Solve (21) when only the mean estimate ``xi = G+ d = d0 mean(f(q))`` is known.

    Summing ``k q = G u - d`` gives ``u = k theta / n + xi``; with ``d0 = xi / mean(f(q))`` the
    rest of (21) is ``k q - u 1 + xi f(q) / mean(f(q)) = 0``, solved from CC. Returns
    ``(q*, d0)``, or ``None`` if ``mean(f)`` is too small to divide by or no solution is found.
    """
    direction = _direction(kind)
    reference = _mean_reference(chain, direction)
    floor = MIN_MEAN_DIRECTION_FRACTION * reference
    k = chain.stiffness
    u = k * theta / chain.n + xi
    q_cc = constant_curvature(chain, theta)
    if abs(float(np.mean(direction.direction(chain, q_cc)))) < floor:
        return None

    def residual(q: Vector) -> Vector:
        f = direction.direction(chain, q)
        return np.asarray(k * q - u + xi * f / np.mean(f), dtype=np.float64)

    q_star, _info, ier, _message = fsolve(residual, q_cc, full_output=True, xtol=1e-12)
    q_star = np.asarray(q_star, dtype=np.float64)
    mean_f = float(np.mean(direction.direction(chain, q_star)))
    if ier != 1 or abs(mean_f) < floor or not np.all(np.isfinite(q_star)):
        return None
    return q_star, xi / mean_f


def read_d0(
    chain: Chain,
    q: Vector,
    estimate: float | None,
    estimate_kind: str | None,
    kind: DisturbanceKind,
) -> float | None:
    """The estimate as ``d0`` for a shape ``q`` already known (the plant's joint angles)."""
    if estimate is None or not math.isfinite(estimate) or kind == "none":
        return None
    if estimate_kind == "d0":
        return estimate
    if estimate_kind != "mean":
        return None
    direction = _direction(kind)
    mean_f = float(np.mean(direction.direction(chain, q)))
    if abs(mean_f) < MIN_MEAN_DIRECTION_FRACTION * _mean_reference(chain, direction):
        return None
    return estimate / mean_f


def reconstruct_shape(
    chain: Chain,
    theta: float,
    *,
    estimate: float | None,
    estimate_kind: str | None,
    kind: DisturbanceKind,
    q: Vector | None = None,
) -> Shape:
    """The shape to draw: the plant's ``q`` if given, else (21) from ``theta`` and the estimate.

    See the module docstring for how ``estimate`` is read; ``kind`` is the direction ``f``.
    """
    if q is not None:
        q = np.asarray(q, dtype=np.float64)
        return Shape(q, "plant", kind, read_d0(chain, q, estimate, estimate_kind, kind))
    q_cc = constant_curvature(chain, theta)
    if (
        estimate is None
        or not math.isfinite(estimate)
        or kind == "none"
        or estimate_kind not in ("d0", "mean")
    ):
        return Shape(q_cc, "constant_curvature", kind, None)
    if kind == "tip_moment":  # matched: CC whatever d0 is; mean(f) = 1 so xi = d0
        return Shape(q_cc, "constant_curvature", kind, estimate)
    if estimate_kind == "d0":
        try:
            q_star = attainable_equilibrium(chain, theta, estimate, _direction(kind)).q
        except ValueError:
            return Shape(q_cc, "constant_curvature", kind, estimate)
        return Shape(q_star, "equilibrium", kind, estimate)
    solved = mean_estimate_equilibrium(chain, theta, estimate, kind)
    if solved is None:
        return Shape(q_cc, "constant_curvature", kind, None)
    return Shape(solved[0], "equilibrium", kind, solved[1])


# ---- geometry in the bending-plane frame [mm] -------------------------------------------


def plane_quat(phi: float) -> Vector:
    """``quat_wxyz`` of the bending-plane frame: a rotation by ``phi`` [rad] about world z."""
    return np.array([math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2)])


def in_plane_mm(points_m: Matrix) -> Matrix:
    """Model points ``(x, y)`` [m], shape (N, 2), as local ``(x, 0, y)`` [mm], shape (N, 3)."""
    points = np.asarray(points_m, dtype=np.float64)
    local: Matrix = np.stack([points[:, 0], np.zeros(len(points)), points[:, 1]], axis=1)
    return MM_PER_M * local


def chain_points_mm(chain: Chain, q: Vector) -> Matrix:
    """Base, joints 1..n and tip in the bending-plane frame [mm], shape (n + 2, 3)."""
    return in_plane_mm(joint_positions(chain, q))


@dataclass(frozen=True)
class Cylinders:
    """One cylinder per segment (stub, then links 1..n) for a unit cylinder along local z.

    Attributes:
        positions: segment mid-points [mm], shape (n + 1, 3).
        wxyzs: rotations about local y by the segment's absolute angle, shape (n + 1, 4).
        lengths: segment lengths [mm], shape (n + 1,).
    """

    positions: Matrix
    wxyzs: Matrix
    lengths: Vector


def link_cylinders(chain: Chain, q: Vector) -> Cylinders:
    """Cylinders along the polyline of :func:`labd.model.joint_positions`, in the plane [mm].

    Segment ``s`` runs from point ``s`` to ``s + 1``; its axis ``(sin a, 0, cos a)`` is local z
    rotated about local y by ``a`` (0 for the stub, ``phi_k = sum q[:k+1]`` for link k).
    """
    points = chain_points_mm(chain, q)
    angles = np.concatenate([[0.0], np.cumsum(np.asarray(q, dtype=np.float64))])
    half = angles / 2
    wxyzs = np.stack([np.cos(half), np.zeros_like(half), np.sin(half), np.zeros_like(half)], 1)
    lengths = MM_PER_M * np.concatenate([[chain.stub_length], chain.lengths])
    return Cylinders(positions=(points[:-1] + points[1:]) / 2, wxyzs=wxyzs, lengths=lengths)
