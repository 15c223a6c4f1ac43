"""The model against identities and independent computations."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labd.model import (
    Chain,
    Disturbance,
    attainable_equilibrium,
    gravity_direction,
    hamiltonian,
    hamiltonian_gradient_q,
    mass_matrix,
    mass_positions,
    tip_force_direction,
    tip_pose,
)

PAPER = Chain.paper(3, length=0.1, mass=1.5, stiffness=5.0, damping=0.01)
angles = st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3).map(np.array)


def appendix_a_mass_matrix(chain: Chain, q: np.ndarray) -> np.ndarray:
    """(A1) for n = 3 written out entry by entry, independently of the general formula."""
    l1, l2, l3 = chain.lengths
    m1, m2, m3 = chain.masses
    c2, c3, c23 = np.cos(q[1]), np.cos(q[2]), np.cos(q[1] + q[2])
    M = np.empty((3, 3))
    M[0, 0] = (m1 * l1**2 / 4 + m2 * (l1**2 + l2**2 / 4 + l1 * l2 * c2)
               + m3 * (l1**2 + l2**2 + l3**2 / 4 + 2 * l1 * l2 * c2
                       + l1 * l3 * c23 + l2 * l3 * c3))
    M[0, 1] = M[1, 0] = (m2 * (l2**2 / 4 + l1 * l2 * c2 / 2)
                         + m3 * (l2**2 + l3**2 / 4 + l1 * l2 * c2
                                 + l1 * l3 * c23 / 2 + l2 * l3 * c3))
    M[0, 2] = M[2, 0] = m3 * (l3**2 / 4 + l1 * l3 * c23 / 2 + l2 * l3 * c3 / 2)
    M[1, 1] = m2 * l2**2 / 4 + m3 * (l2**2 + l3**2 / 4 + l2 * l3 * c3)
    M[1, 2] = M[2, 1] = m3 * (l3**2 / 4 + l2 * l3 * c3 / 2)
    M[2, 2] = m3 * l3**2 / 4
    return M


def kinetic_energy_by_finite_difference(chain: Chain, q: np.ndarray, qdot: np.ndarray) -> float:
    eps = 1e-7
    v = (mass_positions(chain, q + eps * qdot) - mass_positions(chain, q - eps * qdot)) / (2 * eps)
    return 0.5 * float(np.sum(chain.masses * np.sum(v * v, axis=1)))


@given(angles)
def test_general_n_mass_matrix_equals_appendix_a_for_n3(q: np.ndarray) -> None:
    np.testing.assert_allclose(mass_matrix(PAPER, q), appendix_a_mass_matrix(PAPER, q),
                               rtol=1e-12, atol=1e-16)


@given(st.integers(1, 8), st.data())
def test_mass_matrix_is_symmetric_positive_definite(n: int, data: st.DataObject) -> None:
    chain = Chain.paper(n, length=0.2, mass=0.5, stiffness=1.0, damping=0.0)
    q = np.array(data.draw(st.lists(st.floats(-3, 3), min_size=n, max_size=n)))
    M = mass_matrix(chain, q)
    np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-15)
    assert np.linalg.eigvalsh(M).min() > 0


@settings(max_examples=30)
@given(angles, angles)
def test_mass_matrix_gives_the_kinetic_energy_of_the_point_masses(q, qdot) -> None:
    expected = kinetic_energy_by_finite_difference(PAPER, q, qdot)
    assert 0.5 * qdot @ mass_matrix(PAPER, q) @ qdot == pytest.approx(expected, rel=1e-6, abs=1e-12)


@settings(max_examples=30)
@given(angles, angles)
def test_analytic_dH_dq_equals_finite_differences(q, p_scaled) -> None:
    p = 1e-3 * p_scaled
    eps = 1e-6
    numeric = np.array([
        (hamiltonian(PAPER, q + eps * e, p) - hamiltonian(PAPER, q - eps * e, p)) / (2 * eps)
        for e in np.eye(3)
    ])
    np.testing.assert_allclose(hamiltonian_gradient_q(PAPER, q, p), numeric, rtol=1e-5, atol=1e-7)


@settings(max_examples=30)
@given(angles)
def test_tip_force_direction_is_the_gradient_of_the_tip_height(q) -> None:
    eps = 1e-7
    grad = np.array([(tip_pose(PAPER, q + eps * e).y - tip_pose(PAPER, q - eps * e).y) / (2 * eps)
                     for e in np.eye(3)])
    np.testing.assert_allclose(tip_force_direction(PAPER, q), -grad, rtol=1e-6, atol=1e-9)


@settings(max_examples=30)
@given(angles)
def test_gravity_direction_is_the_gradient_of_the_masses_height(q) -> None:
    def weight_potential(qq: np.ndarray) -> float:
        return float(PAPER.masses @ mass_positions(PAPER, qq)[:, 0])

    eps = 1e-7
    grad = np.array([(weight_potential(q + eps * e) - weight_potential(q - eps * e)) / (2 * eps)
                     for e in np.eye(3)])
    np.testing.assert_allclose(gravity_direction(PAPER, q), grad, rtol=1e-6, atol=1e-9)


def test_paper_chain_has_the_papers_link_split() -> None:
    np.testing.assert_allclose(PAPER.lengths, [0.0375, 0.0375, 0.0125])
    assert PAPER.total_length == pytest.approx(0.1)
    assert PAPER.masses.sum() == pytest.approx(1.5 * 0.875)


def test_unmatched_equilibrium_satisfies_21_and_holds_the_tip_angle() -> None:
    force = Disturbance("tip_force", -10.0)
    eq = attainable_equilibrium(PAPER, np.pi / 2, force.d0, force)
    d = force.vector(PAPER, eq.q, 0.0)
    assert eq.q.sum() == pytest.approx(np.pi / 2)
    for i in range(3):
        for j in range(3):
            assert eq.q[i] - eq.q[j] == pytest.approx((d[j] - d[i]) / PAPER.stiffness, abs=1e-9)
    assert np.ptp(eq.q) > 0.01  # not constant curvature


def test_matched_equilibrium_is_constant_curvature() -> None:
    eq = attainable_equilibrium(PAPER, 1.2, -1.0, Disturbance("tip_moment", -1.0))
    np.testing.assert_allclose(eq.q, 0.4)
    assert eq.u == pytest.approx(5.0 * 0.4 - 1.0)


def test_invalid_chains_are_refused() -> None:
    with pytest.raises(ValueError, match="stiffness"):
        Chain.paper(3, length=0.1, mass=1.0, stiffness=-1.0, damping=0.0)
    with pytest.raises(ValueError, match="gravity"):
        Disturbance("gravity", -9.81)
