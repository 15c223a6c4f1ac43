"""Bending angles from a 5-DOF quaternion: identities, independent formulas, the spec's examples."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from labd.model import (
    BaseFrame,
    base_to_field_mm,
    bending_angles,
    coil_axis,
    matrix_to_quat,
    quat_from_bending,
    quat_multiply,
    quat_to_matrix,
    register_base_frame,
)

_quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: float(np.linalg.norm(q)) > 0.1
)
_theta = st.floats(0.02, math.pi - 0.02)
_phi = st.floats(-math.pi + 1e-6, math.pi)
_roll = st.floats(-math.pi, math.pi)


def _random_base(seed: int) -> BaseFrame:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    return BaseFrame(quat_to_matrix(q), origin_mm=rng.normal(0, 100, 3))


def _angle_difference(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


@given(_quats)
def test_quat_to_matrix_is_a_rotation(q: list[float]) -> None:
    r = quat_to_matrix(q)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


@given(_quats)
def test_matrix_to_quat_inverts_quat_to_matrix(q: list[float]) -> None:
    back = matrix_to_quat(quat_to_matrix(q))
    unit = np.asarray(q) / np.linalg.norm(q)
    # q and -q are the same rotation.
    assert min(np.linalg.norm(back - unit), np.linalg.norm(back + unit)) < 1e-9


@given(_quats, _quats)
def test_quat_product_composes_rotations(a: list[float], b: list[float]) -> None:
    np.testing.assert_allclose(
        quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-9
    )


def test_spec_bx_example_quaternion_is_theta_30_phi_45() -> None:
    # ndi-aurora.md section 6: q = (0.96593, -0.18301, 0.18301, 0) was built for θ=30°, φ=45°.
    theta, phi = bending_angles((0.96593, -0.18301, 0.18301, 0.0))
    assert math.degrees(theta) == pytest.approx(30.0, abs=1e-3)
    assert math.degrees(phi) == pytest.approx(45.0, abs=1e-3)


@given(_theta, _phi)
def test_coil_axis_matches_the_constant_curvature_tip_axis(theta: float, phi: float) -> None:
    # Tip z-axis of a constant-curvature arc (Webster & Jones; spec S7), written independently.
    expected = [math.cos(phi) * math.sin(theta), math.sin(phi) * math.sin(theta), math.cos(theta)]
    np.testing.assert_allclose(coil_axis(quat_from_bending(theta, phi)), expected, atol=1e-12)


@given(_theta, _phi, _roll, st.integers(0, 2**32 - 1))
def test_bending_angles_invert_quat_from_bending(
    theta: float, phi: float, roll: float, seed: int
) -> None:
    base = _random_base(seed)
    got_theta, got_phi = bending_angles(quat_from_bending(theta, phi, base, roll_rad=roll), base)
    assert got_theta == pytest.approx(theta, abs=1e-9)
    assert _angle_difference(got_phi, phi) < 1e-8


@given(_theta, _phi, st.lists(_roll, min_size=2, max_size=5), st.integers(0, 2**32 - 1))
def test_roll_about_the_coil_axis_does_not_matter(
    theta: float, phi: float, rolls: list[float], seed: int
) -> None:
    base = _random_base(seed)
    q0 = quat_from_bending(theta, phi, base)
    angles = bending_angles(q0, base)
    for roll in rolls:
        # Roll applied as the sensor would: about its own (local) z-axis.
        turned = quat_multiply(q0, [math.cos(roll / 2), 0.0, 0.0, math.sin(roll / 2)])
        if abs(math.remainder(roll, 2 * math.pi)) > 0.1:  # the sensor really turned
            assert not np.allclose(quat_to_matrix(turned), quat_to_matrix(q0), atol=1e-3)
        got = bending_angles(turned, base)
        assert got[0] == pytest.approx(angles[0], abs=1e-9)
        assert _angle_difference(got[1], angles[1]) < 1e-8


def test_unnormalised_quaternions_are_normalised_first() -> None:
    q = quat_from_bending(0.4, -1.2)
    assert bending_angles(1.7 * q) == pytest.approx(bending_angles(q))


def test_a_zero_quaternion_is_refused() -> None:
    with pytest.raises(ValueError, match="normalised"):
        bending_angles((0.0, 0.0, 0.0, 0.0))


def test_base_frame_rejects_a_reflection() -> None:
    with pytest.raises(ValueError, match="rotation"):
        BaseFrame(np.diag([1.0, 1.0, -1.0]))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_registration_from_the_straight_pose_makes_it_theta_zero(seed: int) -> None:
    truth = _random_base(seed)
    straight = quat_from_bending(0.0, 0.0, truth, roll_rad=0.7)
    base = register_base_frame(straight)
    assert bending_angles(straight, base)[0] == pytest.approx(0.0, abs=1e-7)
    # The axis is right, so theta agrees with the true base for any bend; phi only up to an offset.
    for theta, phi in [(0.3, 0.5), (1.0, -2.0), (2.5, 3.0)]:
        q = quat_from_bending(theta, phi, truth, roll_rad=-1.1)
        assert bending_angles(q, base)[0] == pytest.approx(theta, abs=1e-9)


@pytest.mark.parametrize("reference_phi", [0.0, 1.0, -2.5])
def test_registration_with_a_known_bend_fixes_phi(reference_phi: float) -> None:
    truth = _random_base(7)
    straight = quat_from_bending(0.0, 0.0, truth)
    reference = quat_from_bending(0.35, reference_phi, truth, roll_rad=0.4)
    base = register_base_frame(straight, reference, reference_phi_rad=reference_phi)
    np.testing.assert_allclose(base.rotation_fb, truth.rotation_fb, atol=1e-9)
    for theta, phi in [(0.2, 0.1), (1.3, -1.7), (0.8, 2.9)]:
        got_theta, got_phi = bending_angles(quat_from_bending(theta, phi, truth), base)
        assert got_theta == pytest.approx(theta, abs=1e-9)
        assert _angle_difference(got_phi, phi) < 1e-8


def test_registration_refuses_a_reference_bend_that_is_straight() -> None:
    straight = quat_from_bending(0.0, 0.0)
    with pytest.raises(ValueError, match="straight"):
        register_base_frame(straight, quat_from_bending(0.01, 1.0))


def test_base_to_field_places_points() -> None:
    base = BaseFrame(
        quat_to_matrix([math.cos(0.25 * math.pi), 0, 0, math.sin(0.25 * math.pi)]),
        origin_mm=[1.0, 2.0, -300.0],
    )
    # A rotation of 90° about z maps x_B onto y_F.
    np.testing.assert_allclose(base_to_field_mm([10.0, 0.0, 5.0], base), [1.0, 12.0, -295.0])
