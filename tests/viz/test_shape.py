"""The shape the view draws, against (21) and the model's kinematics."""

import math

import numpy as np
import pytest

from labd.model import (
    Chain,
    Disturbance,
    attainable_equilibrium,
    gravity_direction,
    joint_positions,
    quat_to_matrix,
    tip_force_direction,
)
from labd.viz import (
    chain_points_mm,
    constant_curvature,
    disturbance_kind,
    link_cylinders,
    mean_estimate_equilibrium,
    read_d0,
    reconstruct_shape,
)

PAPER = Chain.paper(3, length=0.1, mass=1.5, stiffness=5.0, damping=0.01)
LONG = Chain.paper(30, length=0.03, mass=0.0015, stiffness=0.004, damping=0.03)


def assert_21(chain: Chain, q: np.ndarray, theta: float, d: np.ndarray) -> None:
    """(21): q_i - q_j = (d_j - d_i) / k for all pairs, and sum q = theta."""
    k = chain.stiffness
    np.testing.assert_allclose(q[:, None] - q[None, :], (d[None, :] - d[:, None]) / k, atol=1e-9)
    assert math.isclose(q.sum(), theta, abs_tol=1e-9)


@pytest.mark.parametrize(
    ("estimate", "estimate_kind", "kind"),
    [
        (None, None, "tip_force"),  # no estimate
        (-10.0, "integral", "tip_force"),  # the PID's integral term is not a disturbance
        (-10.0, "d0", "none"),  # no known direction
        (-1.0, "d0", "tip_moment"),  # matched
        (-1.0, "mean", "tip_moment"),
        (math.nan, "d0", "tip_force"),
    ],
)
def test_constant_curvature_without_an_unmatched_estimate(estimate, estimate_kind, kind):
    shape = reconstruct_shape(PAPER, 1.2, estimate=estimate, estimate_kind=estimate_kind, kind=kind)
    assert shape.source == "constant_curvature"
    np.testing.assert_allclose(shape.q, np.full(3, 0.4))
    assert shape.tip_force_n is None


def test_matched_estimate_is_read_as_d0_but_keeps_cc():
    shape = reconstruct_shape(PAPER, 1.2, estimate=-1.0, estimate_kind="mean", kind="tip_moment")
    assert shape.d0 == -1.0 and shape.source == "constant_curvature"


@pytest.mark.parametrize("chain", [PAPER, LONG], ids=["n3", "n30"])
def test_d0_estimate_goes_through_21(chain):
    d0 = -10.0 if chain is PAPER else -0.03
    shape = reconstruct_shape(chain, 1.0, estimate=d0, estimate_kind="d0", kind="tip_force")
    assert shape.source == "equilibrium" and shape.tip_force_n == d0
    assert_21(chain, shape.q, 1.0, d0 * tip_force_direction(chain, shape.q))
    assert np.ptp(shape.q) > 1e-3  # a tip force is unmatched: not constant curvature


@pytest.mark.parametrize(("kind", "xi"), [("tip_force", -0.2), ("gravity", 0.05)])
def test_mean_estimate_solves_21_and_the_mean_together(kind, xi):
    theta = 1.0
    solved = mean_estimate_equilibrium(PAPER, theta, xi, kind)
    assert solved is not None
    q, d0 = solved
    direction = Disturbance(kind)
    f = direction.direction(PAPER, q)
    assert math.isclose(d0 * f.mean(), xi, rel_tol=1e-9)  # G+ d = xi
    assert_21(PAPER, q, theta, d0 * f)
    # Independently: the model's (21) solver with that d0 returns the same shape.
    np.testing.assert_allclose(attainable_equilibrium(PAPER, theta, d0, direction).q, q, atol=1e-8)
    shape = reconstruct_shape(PAPER, theta, estimate=xi, estimate_kind="mean", kind=kind)
    assert shape.source == "equilibrium"
    np.testing.assert_allclose(shape.q, q)


def test_mean_estimate_with_the_plant_q_is_a_division():
    q = np.array([0.5, 0.4, 0.2])
    xi = -0.3
    assert read_d0(PAPER, q, xi, "mean", "tip_force") == pytest.approx(
        xi / tip_force_direction(PAPER, q).mean()
    )
    assert read_d0(PAPER, q, xi, "mean", "gravity") == pytest.approx(
        xi / gravity_direction(PAPER, q).mean()
    )
    shape = reconstruct_shape(PAPER, 1.1, estimate=xi, estimate_kind="mean", kind="tip_force", q=q)
    assert shape.source == "plant"
    np.testing.assert_array_equal(shape.q, q)


def test_tip_force_is_not_read_from_a_nearly_straight_robot():
    # f -> 0 as theta -> 0: dividing the mean estimate by it would give any force at all.
    assert mean_estimate_equilibrium(PAPER, 1e-4, -0.01, "tip_force") is None
    shape = reconstruct_shape(PAPER, 1e-4, estimate=-0.01, estimate_kind="mean", kind="tip_force")
    assert shape.source == "constant_curvature" and shape.d0 is None


def test_disturbance_kind_falls_back_to_the_assumed_one():
    assert disturbance_kind("tip_force") == "tip_force"
    assert disturbance_kind("none", "tip_force") == "tip_force"
    assert disturbance_kind("gravity", "tip_force") == "gravity"
    assert disturbance_kind("something else") == "none"


@pytest.mark.parametrize("q", [[0.0, 0.0, 0.0], [0.5, -0.2, 1.1], [-1.0, 0.3, 0.3]])
def test_cylinders_run_along_the_joint_polyline(q):
    q = np.asarray(q)
    cylinders = link_cylinders(PAPER, q)
    axes = np.array([quat_to_matrix(w)[:, 2] for w in cylinders.wxyzs])
    half = axes * cylinders.lengths[:, None] / 2
    points = chain_points_mm(PAPER, q)
    np.testing.assert_allclose(cylinders.positions - half, points[:-1], atol=1e-9)
    np.testing.assert_allclose(cylinders.positions + half, points[1:], atol=1e-9)
    planar = joint_positions(PAPER, q) * 1000.0
    np.testing.assert_allclose(points[:, [0, 2]], planar)
    np.testing.assert_allclose(points[:, 1], 0.0)


def test_constant_curvature_shares_the_tip_angle():
    np.testing.assert_allclose(constant_curvature(LONG, 0.6), np.full(30, 0.02))
