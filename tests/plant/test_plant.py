"""The plant's integrator against energy conservation and an independent stiff solver."""

import numpy as np
import pytest

from labd.model import Chain, Disturbance, hamiltonian
from labd.plant import Plant

PAPER = Chain.paper(3, length=0.1, mass=1.5, stiffness=5.0, damping=0.01)


def test_energy_is_conserved_without_damping_or_input() -> None:
    chain = PAPER.with_parameters(damping=0.0)
    plant = Plant(chain, q0=np.array([0.3, -0.2, 0.4]), integrator="radau",
                  rtol=1e-10, atol=1e-13)
    h0 = hamiltonian(chain, plant.q, plant.p)
    for _ in range(20):
        plant.step(0.0, 0.005)
    assert hamiltonian(chain, plant.q, plant.p) == pytest.approx(h0, rel=1e-6)
    assert np.ptp(plant.q) > 0  # it moved


def test_ros2_never_creates_energy_and_its_dissipation_shrinks_with_the_step() -> None:
    # L-stability damps the stiff modes a little: the loss must fall as the step does.
    chain = PAPER.with_parameters(damping=0.0)
    losses = []
    for max_step in (1e-4, 5e-5):
        plant = Plant(chain, q0=np.array([0.3, -0.2, 0.4]), max_step_s=max_step)
        h0 = hamiltonian(chain, plant.q, plant.p)
        plant.step(0.0, 0.05)
        losses.append(h0 - hamiltonian(chain, plant.q, plant.p))
    assert 0 < losses[1] < losses[0] / 2


def test_energy_decays_with_damping() -> None:
    plant = Plant(PAPER, q0=np.array([0.3, -0.2, 0.4]))
    h0 = hamiltonian(PAPER, plant.q, plant.p)
    plant.step(0.0, 0.5)
    assert hamiltonian(PAPER, plant.q, plant.p) < 0.5 * h0


def test_ros2_agrees_with_scipy_radau_under_a_switched_on_tip_force() -> None:
    force = Disturbance("tip_force", -10.0, onset_s=0.33)
    fast = Plant(PAPER, force)
    reference = Plant(PAPER, force, integrator="radau", rtol=1e-9, atol=1e-12)
    for k in range(60):
        u = 2.0 + 0.5 * np.sin(k / 5)
        fast.step(u, 0.025)
        reference.step(u, 0.025)
    np.testing.assert_allclose(fast.q, reference.q, atol=5e-3)
    assert fast.t == pytest.approx(1.5)


def test_constant_moment_settles_at_the_static_equilibrium() -> None:
    plant = Plant(PAPER)
    for _ in range(400):
        plant.step(1.0, 0.025)
    np.testing.assert_allclose(plant.q, 1.0 / PAPER.stiffness, atol=1e-3)
    assert abs(plant.theta_dot) < 1e-2


def test_bad_steps_are_refused_and_change_nothing() -> None:
    plant = Plant(PAPER)
    with pytest.raises(ValueError, match="finite"):
        plant.step(float("nan"), 0.025)
    with pytest.raises(ValueError):
        plant.step(1.0, 0.0)
    assert plant.t == 0.0 and not plant.q.any()


def test_rodas3_agrees_with_scipy_radau_under_a_switched_on_tip_force() -> None:
    force = Disturbance("tip_force", -10.0, onset_s=0.33)
    fast = Plant(PAPER, force, integrator="rodas3")
    reference = Plant(PAPER, force, integrator="radau", rtol=1e-9, atol=1e-12)
    for k in range(60):
        u = 2.0 + 0.5 * np.sin(k / 5)
        fast.step(u, 0.025)
        reference.step(u, 0.025)
    np.testing.assert_allclose(fast.q, reference.q, atol=1e-5)


def test_a_lagged_input_is_integrated_with_the_plant() -> None:
    # The input relaxes as exp(-t / lag): against Radau fed the same curve in 0.5 ms holds.
    lagged = Plant(PAPER, integrator="rodas3")
    reference = Plant(PAPER, integrator="radau", rtol=1e-9, atol=1e-12)
    u, held, lag = 0.0, 0.0, 0.05
    for k in range(20):
        target = 1.0 + 0.5 * np.sin(k / 3)
        u = lagged.step_lagged(u, target, lag, 0.025)
        for _ in range(50):
            held = target + (held - target) * np.exp(-0.0005 / lag)
            reference.step(target + (held - target) * np.exp(0.00025 / lag), 0.0005)
    assert u == pytest.approx(held, rel=1e-6)
    np.testing.assert_allclose(lagged.q, reference.q, atol=2e-4)
    with pytest.raises(ValueError, match="rodas3"):
        Plant(PAPER).step_lagged(0.0, 1.0, lag, 0.025)


def test_a_lagged_step_across_the_disturbance_onset_integrates_each_part_once() -> None:
    # The onset falls inside a tick: the lagged step must not go over [t, onset] twice.
    force = Disturbance("tip_force", -10.0, onset_s=0.2625)
    lagged = Plant(PAPER, force, integrator="rodas3", rtol=1e-8, atol=1e-11)
    reference = Plant(PAPER, force, integrator="radau", rtol=1e-9, atol=1e-12)
    u, held, lag, target = 0.0, 0.0, 0.05, 1.5
    for _ in range(16):
        u = lagged.step_lagged(u, target, lag, 0.025)
        for _ in range(50):
            held = target + (held - target) * np.exp(-0.0005 / lag)
            reference.step(target + (held - target) * np.exp(0.00025 / lag), 0.0005)
    assert lagged.t == pytest.approx(reference.t)
    np.testing.assert_allclose(lagged.q, reference.q, atol=2e-4)
