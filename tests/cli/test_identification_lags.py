"""The identification's step fit on the sim rig at regulator lags other than the profile's.

The sim rig (the plant (2) of the sim profile, its regulators a first-order lag) is driven
tick by tick as the daemon's open-loop mode drives it (40 Hz, the profile's slew limit) with
the identification's steps; the fit must find the profile's damping and the lag it was given,
whether the regulators are faster or slower than the manipulator's slowest mode (about 45/s
of decay), with no knowledge of the lag. Without tracker noise, so what is left is the
method's own bias; the noise's share is the daemon test's (tests/cli/test_identify_export.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from labd.cli._identification import fit_steps
from labd.model import Chain
from labd.profiles import load_profile
from labd.rig import build_rig

SIM = load_profile("sim")


def steps_run(lag_s: float) -> list[dict[str, float]]:
    """Rows as the recorder writes them: theta at the tick, then the command sent at it."""
    emulator = SIM.emulator
    assert emulator is not None
    profile = SIM.model_copy(update={"emulator": emulator.model_copy(
        update={"regulator_lag_s": lag_s, "tracker_noise_deg_rms": 0.0})})
    rig = build_rig(profile)
    period = 1.0 / profile.loop.rate_hz
    slew = profile.actuation.max_slew_bar_per_s * period
    schedule = [((0.0, 0.0, 0.0), 0.6)]
    for chamber in (0, 1):
        for _ in range(2):
            schedule += [(tuple(1.0 if i == chamber else 0.0 for i in range(3)), 0.6),
                         ((0.0, 0.0, 0.0), 0.6)]
    rows, tick, sent = [], 0, np.zeros(3)
    for target, hold in schedule:
        for _ in range(round(hold / period)):
            tick += 1
            rig.advance(tick * period)
            sample = rig.read()
            assert sample is not None
            sent = np.clip(np.array(target), sent - slew, sent + slew)
            rig.actuate(sent)
            rows.append({"t": tick * period, "theta": sample.theta, "phi": sample.phi,
                         **{f"pressures_bar.{i}": float(sent[i]) for i in range(3)}})
    return rows


@pytest.mark.parametrize("lag_s", [0.02, 0.1])
def test_the_step_fit_finds_the_damping_behind_any_regulator_lag(lag_s: float) -> None:
    plant, actuation = SIM.plant, SIM.actuation
    chain = Chain.paper(plant.joints, length=plant.length_m, mass=plant.mass_kg,
                        stiffness=plant.stiffness_n_m_per_rad, damping=0.0)
    slope = plant.joints * actuation.moment_per_bar_n_m / plant.stiffness_n_m_per_rad
    fit = fit_steps(steps_run(lag_s), slope, 0.0, chain, settle_s=0.3, regulator_lag_s=None)
    damping = fit.time_constant_s * plant.stiffness_n_m_per_rad
    # The lumped single-inertia model this replaced was 2.0 % and 1.0 % low on these runs.
    assert damping == pytest.approx(plant.damping_n_m_s_per_rad, rel=0.005)
    assert fit.regulator_lag_s == pytest.approx(lag_s, rel=0.01)
    assert fit.steps == 8 and fit.rms_residual_rad < 5e-4


def test_the_chain_comes_from_the_daemons_profile_or_the_options() -> None:
    from argparse import Namespace

    from labd.cli._identify import _chain

    unknown = Namespace(joints=None, length=None, mass=None, stiffness=0.004)
    with pytest.raises(ValueError, match="give --joints, --length and --mass"):
        _chain(unknown, "no-such-profile")
    given = _chain(Namespace(joints=2, length=0.05, mass=0.002, stiffness=0.004),
                   "no-such-profile")
    assert given.n == 2
    assert float(sum(given.lengths)) + given.stub_length == pytest.approx(0.05)
    sim = _chain(Namespace(joints=None, length=None, mass=0.003, stiffness=0.004), "sim")
    assert sim.n == SIM.plant.joints
    assert float(sum(sim.lengths)) + sim.stub_length == pytest.approx(SIM.plant.length_m)
    # the moving links carry their share of the mass (the stub at the base does not move)
    assert float(sum(sim.masses)) == pytest.approx(0.003 * sum(sim.lengths) / SIM.plant.length_m)
