"""Bending angles of the tip from a 5-DOF sensor's quaternion (ndi-aurora.md sections 9-10).

Frames: ``F`` is the tracker's field generator frame (positions in mm, as the device reports
them); ``B`` is the manipulator's base frame, with ``z_B`` along the undeflected axis and
``x_B`` the reference of the bending-plane angle. ``R_FB`` (columns: the axes of ``B`` written
in ``F``) and the origin of ``B`` in ``F`` come from a registration (:func:`register_base_frame`).

A 5-DOF sensor is one coil: it measures its axis ``a = R(q) e_z`` but not its roll about that
axis. The two angles use ``a`` only, so the roll in the quaternion never matters:

    a_B   = R_FB^T R(q) e_z
    theta = atan2(sqrt(a_x^2 + a_y^2), a_z)     tip bending angle, 0 <= theta <= pi   [rad]
    phi   = atan2(a_y, a_x)                     bending-plane angle from x_B, (-pi, pi] [rad]

For a constant-curvature section (and for the paper's planar chain, whose tip rotation is
``theta = sum(q)``) this ``theta`` is the tip angle and ``phi`` the plane it bends in. ``phi`` is
undefined as theta -> 0: callers that need it there hold the last value.

Quaternions are ``quat_wxyz`` (Hamilton, scalar first, as the Aurora sends them) and are
normalised before use; the TX text format's four decimals leave them slightly off unit length.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from labd.model._chain import Matrix, Vector

_E_Z = np.array([0.0, 0.0, 1.0])


def _unit_quat(quat_wxyz: Sequence[float] | Vector) -> Vector:
    q = np.asarray(quat_wxyz, dtype=np.float64).reshape(4)
    norm = float(np.linalg.norm(q))
    if not (norm > 1e-9 and math.isfinite(norm)):
        raise ValueError(f"quaternion {q.tolist()} cannot be normalised")
    return q / norm


def quat_to_matrix(quat_wxyz: Sequence[float] | Vector) -> Matrix:
    """Rotation matrix ``R(q)`` of a (normalised) quaternion, shape (3, 3) (Guide B.4)."""
    w, x, y, z = _unit_quat(quat_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(rotation: Matrix) -> Vector:
    """Convert a rotation matrix to a unit ``quat_wxyz`` with ``w >= 0`` (Shepperd's method)."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = float(np.trace(r))
    # Pivot on the largest of w, x, y, z to keep the square root away from zero.
    candidates = [trace, r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4]
    quat = _unit_quat(q)
    return quat if quat[0] >= 0 else -quat


def quat_multiply(a_wxyz: Sequence[float] | Vector, b_wxyz: Sequence[float] | Vector) -> Vector:
    """Hamilton product ``a ⊗ b`` (rotate by ``b`` first, then by ``a``)."""
    aw, ax, ay, az = np.asarray(a_wxyz, dtype=np.float64)
    bw, bx, by, bz = np.asarray(b_wxyz, dtype=np.float64)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def coil_axis(quat_wxyz: Sequence[float] | Vector) -> Vector:
    """Return the coil axis ``R(q) e_z`` in the quaternion's frame, shape (3,)."""
    return quat_to_matrix(quat_wxyz)[:, 2]


@dataclass(frozen=True)
class BaseFrame:
    """The manipulator's base frame B as seen by the tracker.

    Attributes:
        rotation_fb: ``R_FB``, shape (3, 3): columns are ``x_B, y_B, z_B`` in F.
        origin_mm: origin of B in F [mm], shape (3,).
    """

    rotation_fb: Matrix = field(default_factory=lambda: np.eye(3))
    origin_mm: Vector = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        rotation = np.asarray(self.rotation_fb, dtype=np.float64).reshape(3, 3)
        if (
            not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
            or np.linalg.det(rotation) < 0
        ):
            raise ValueError("rotation_fb must be a proper rotation matrix")
        object.__setattr__(self, "rotation_fb", rotation)
        object.__setattr__(
            self, "origin_mm", np.asarray(self.origin_mm, dtype=np.float64).reshape(3)
        )

    @property
    def quat_wxyz(self) -> Vector:
        """``R_FB`` as a unit quaternion."""
        return matrix_to_quat(self.rotation_fb)


def register_base_frame(
    straight_quat_wxyz: Sequence[float] | Vector,
    reference_bend_quat_wxyz: Sequence[float] | Vector | None = None,
    *,
    reference_phi_rad: float = 0.0,
    origin_mm: Sequence[float] | Vector = (0.0, 0.0, 0.0),
) -> BaseFrame:
    """Register the base frame from a reading of the undeflected manipulator.

    The straight pose's coil axis becomes ``z_B``. A 5-DOF reading cannot fix the azimuth
    about it; a second reading bent in a known plane (``reference_bend_quat_wxyz``, bent at
    ``phi = reference_phi_rad``) does: ``x_B`` is rotated so that reading's phi comes out as
    ``reference_phi_rad``. Without it, ``x_B`` is the field generator's ``x`` (or ``y``, if
    ``x`` is nearly along the axis) projected onto the plane normal to ``z_B``.
    ``origin_mm`` is the base origin in F [mm]; angles do not depend on it.
    """
    z_b = coil_axis(straight_quat_wxyz)
    seed = np.array([1.0, 0.0, 0.0]) if abs(z_b[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    if reference_bend_quat_wxyz is not None:
        bent = coil_axis(reference_bend_quat_wxyz)
        in_plane = bent - (bent @ z_b) * z_b
        if np.linalg.norm(in_plane) < math.sin(math.radians(2.0)):
            raise ValueError("the reference bend is within 2 degrees of straight: phi is undefined")
        # The bent axis lies at reference_phi from x_B: rotate it back about z_B by that angle.
        seed = _rotate_about(in_plane, z_b, -reference_phi_rad)
    x_b = seed - (seed @ z_b) * z_b
    x_b /= np.linalg.norm(x_b)
    y_b = np.cross(z_b, x_b)
    return BaseFrame(rotation_fb=np.column_stack([x_b, y_b, z_b]), origin_mm=np.asarray(origin_mm))


def _rotate_about(v: Vector, axis: Vector, angle: float) -> Vector:
    # Rodrigues' formula, axis of unit length.
    c, s = math.cos(angle), math.sin(angle)
    return np.asarray(v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1 - c))


def bending_angles(
    quat_wxyz: Sequence[float] | Vector, base: BaseFrame | None = None
) -> tuple[float, float]:
    """``(theta, phi)`` [rad] of the coil axis relative to ``base`` (identity: the F frame).

    theta in [0, pi] is the angle from ``z_B``; phi in (-pi, pi] the plane angle from ``x_B``.
    Independent of the roll about the coil axis.
    """
    axis_f = coil_axis(quat_wxyz)
    a = axis_f if base is None else base.rotation_fb.T @ axis_f
    theta = math.atan2(math.hypot(a[0], a[1]), a[2])
    phi = math.atan2(a[1], a[0])
    return theta, phi


def quat_from_bending(
    theta: float, phi: float, base: BaseFrame | None = None, *, roll_rad: float = 0.0
) -> Vector:
    """Build a quaternion in F whose coil axis has the bending angles ``(theta, phi)`` [rad].

    In B this is the minimal rotation from ``z_B`` to ``d = (sin θ cos φ, sin θ sin φ, cos θ)``,
    ``q_B = (cos θ/2, -sin φ sin θ/2, cos φ sin θ/2, 0)``, then a roll ``roll_rad`` about the coil
    axis (invisible to a 5-DOF sensor), then ``R_FB``: ``q_F = q_FB ⊗ q_B ⊗ (cos ψ/2, 0, 0,
    sin ψ/2)``. Inverse of :func:`bending_angles`.
    """
    half = theta / 2
    q_b = np.array(
        [math.cos(half), -math.sin(phi) * math.sin(half), math.cos(phi) * math.sin(half), 0.0]
    )
    roll = np.array([math.cos(roll_rad / 2), 0.0, 0.0, math.sin(roll_rad / 2)])
    q = quat_multiply(q_b, roll)
    if base is not None:
        q = quat_multiply(base.quat_wxyz, q)
    return _unit_quat(q)


def base_to_field_mm(point_b_mm: Sequence[float] | Vector, base: BaseFrame) -> Vector:
    """Express a point given in B [mm] in F [mm]: ``origin + R_FB p_B``."""
    return np.asarray(base.origin_mm + base.rotation_fb @ np.asarray(point_b_mm, dtype=np.float64))
