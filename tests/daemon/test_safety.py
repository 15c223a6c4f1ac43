"""Nothing quietly takes the robot outside what is safe: gains checked for every law, the
linearised loop's warnings borne out by the simulated plant, setpoints the chambers cannot hold
warned about, the envelope a FAULT, saturation reported and never wound up (virtual time)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from clocks import VirtualClock

from labd.daemon import Snapshot, State
from labd.daemon.control import ControllerRejected, Daemon, SetpointRefused
from labd.model import Disturbance
from labd.profiles import load_profile
from labd.rig import SimRig, build_rig

PERIOD = 0.025
COMPACT = {"kv": 1e-3, "kp": 1e-5, "km": 20.0, "alpha": 10.0, "n": 3.0}
PID = {"Kp": 2e-4, "Kv": 0.0, "Ki": 2e-3}


def make() -> tuple[Daemon, SimRig, VirtualClock]:
    clock = VirtualClock()
    profile = load_profile("sim")
    rig = build_rig(profile, start_s=clock.now)
    assert isinstance(rig, SimRig)
    return Daemon(profile, rig, clock=clock), rig, clock


def run_for(daemon: Daemon, clock: VirtualClock, seconds: float) -> list[Snapshot]:
    out = []
    for _ in range(round(seconds / PERIOD)):
        clock.now += PERIOD
        out.append(daemon.tick(clock.now, clock.now))
    return out


@pytest.mark.parametrize(("kind", "gains", "field"), [
    ("pid", {"Kp": -1.0, "Kv": 0.0, "Ki": 0.0}, "gains.Kp"),  # positive feedback
    ("pid", {"Kp": 2e-4, "Kv": -1000.0, "Ki": 0.0}, "gains.Kv"),  # negative damping
    ("pid", {"Kp": 2e-4, "Kv": 0.0, "Ki": -1e-3}, "gains.Ki"),
    ("pid", {"Kp": math.inf, "Kv": 0.0, "Ki": 0.0}, "gains.Kp"),
    ("compact", {**COMPACT, "gamma": -1e-3}, "gains.gamma"),  # kp + gamma < 0
    ("compact", {**COMPACT, "kv": math.nan}, "gains.kv"),
])
def test_gains_that_make_positive_feedback_or_are_not_finite_are_refused(
    kind: str, gains: dict[str, float], field: str
) -> None:
    daemon, _, _ = make()
    before = daemon.controller
    with pytest.raises(ControllerRejected) as refused:
        daemon.set_controller(kind, gains)
    assert refused.value.field == field
    assert daemon.controller is before


def test_pid_gains_get_warnings_from_the_linearised_loop() -> None:
    daemon, _, _ = make()
    daemon.set_setpoint(1.0)
    assert daemon.set_controller("pid", PID) == []
    (huge,) = daemon.set_controller("pid", {"Kp": 1e300, "Kv": 0.0, "Ki": 0.0})
    assert huge.startswith("closed loop unstable")
    # Margin 1.48 on the sim profile (10 ms regulators; 5e-3 was marginal behind 50 ms ones).
    (small,) = daemon.set_controller("pid", {"Kp": 2e-3, "Kv": 0.0, "Ki": 0.0})
    assert small.startswith("small gain margin")
    assert daemon.warnings == [small]


def test_what_the_linearised_loop_predicts_is_what_the_simulated_plant_does() -> None:
    # Stable: settles; unstable: keeps oscillating (the chambers' limits bound it).
    spread = {}
    for name, gains in (("stable", PID), ("unstable", {"Kp": 1e-2, "Kv": 0.0, "Ki": 0.0})):
        daemon, _, clock = make()
        warnings = daemon.set_controller("pid", gains)
        assert any("unstable" in w for w in warnings) == (name == "unstable")
        daemon.set_setpoint(1.0)
        daemon.arm()
        theta = [s.theta for s in run_for(daemon, clock, 5.0)[-60:]]  # the last 1.5 s
        spread[name] = max(theta) - min(theta)
    assert spread["stable"] < 0.05 < 0.2 < spread["unstable"]


def test_the_compact_law_default_gains_pass_and_too_stiff_ones_are_warned() -> None:
    daemon, _, _ = make()
    assert daemon.set_controller("compact", COMPACT) == []
    warned = daemon.set_controller("compact", {**COMPACT, "kp": 1e-3})
    assert any(w.startswith("closed loop unstable") for w in warned)


def test_setpoints_outside_the_envelope_are_refused_and_change_nothing() -> None:
    daemon, _, _ = make()
    low, high = daemon.envelope_rad
    assert (low, high) == pytest.approx((-0.3, 2.25 + 0.3))
    for theta in (-1.0, 3.0):
        with pytest.raises(SetpointRefused, match="envelope"):
            daemon.set_setpoint(theta)
    assert daemon.setpoint.theta_rad == 0.0


def test_setpoints_the_chambers_cannot_hold_are_warned_about_when_set() -> None:
    daemon, rig, _ = make()
    (above,) = daemon.set_setpoint(2.4).warnings
    assert "saturate" in above and "2.25 rad" in above
    (below,) = daemon.set_setpoint(-0.2).warnings
    assert "pulling moment" in below
    assert daemon.set_setpoint(1.0).warnings == []
    # A 20 g tip mass with the robot pointing up bends it further: near the base pose the
    # chambers would have to pull.
    rig.set_disturbance(Disturbance("tip_force", -0.02 * 9.81))
    assert any("pulling moment" in w and "tip_force" in w
               for w in daemon.setpoint_warnings())


def test_leaving_the_envelope_for_a_few_ticks_is_a_fault_that_vents_and_says_why() -> None:
    daemon, rig, clock = make()
    daemon.set_setpoint(1.0)
    daemon.arm()
    run_for(daemon, clock, 2.0)
    assert daemon.state is State.RUNNING
    rig.set_disturbance(Disturbance("tip_moment", -0.004))  # bends it to ~3 rad and beyond
    snapshots = run_for(daemon, clock, 3.0)
    assert daemon.state is State.FAULT
    assert daemon.fault is not None and daemon.fault.startswith("envelope: theta = ")
    assert "for 4 ticks" in daemon.fault
    first_out = next(i for i, s in enumerate(snapshots) if s.theta > daemon.envelope_rad[1])
    fault_at = next(i for i, s in enumerate(snapshots) if s.state is State.FAULT)
    assert fault_at - first_out <= daemon.envelope_ticks
    assert not rig._target.any() and snapshots[-1].pressures_bar == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(("kind", "gains"), [("compact", COMPACT), ("pid", PID)])
def test_saturation_is_reported_while_it_lasts_and_nothing_winds_up(
    kind: str, gains: dict[str, float]
) -> None:
    daemon, _, clock = make()
    daemon.set_controller(kind, gains)
    daemon.set_setpoint(2.4)  # beyond the 2.25 rad the chambers hold
    daemon.arm()
    at_10 = run_for(daemon, clock, 5.0)[-1]
    at_20 = run_for(daemon, clock, 4.0)[-1]
    for s in (at_10, at_20):
        assert s.saturation == "pressure limit" and s.u_applied == pytest.approx(3e-3)
        assert s.theta == pytest.approx(2.25, abs=0.03)  # where the chambers stop it
    assert daemon.saturation is not None and daemon.saturation["since_s"] < at_10.t - 2
    # No integrator or estimate grew over four more saturated seconds.
    assert at_20.estimate == pytest.approx(at_10.estimate, abs=1e-6)
    assert at_20.u == pytest.approx(at_10.u, rel=1e-3)
    daemon.set_setpoint(1.0)
    back = run_for(daemon, clock, 4.0)
    assert back[-1].saturation is None and daemon.saturation is None
    assert back[-1].theta == pytest.approx(1.0, abs=0.05)
    # Unwound: the input leaves its limit within a few ticks of the new goal.
    assert next(i for i, s in enumerate(back) if s.saturation != "pressure limit") <= 3


def test_a_law_that_wants_to_pull_is_reported_as_saturated_at_zero() -> None:
    daemon, _, clock = make()
    daemon.set_controller("pid", {"Kp": 2e-3, "Kv": 0.0, "Ki": 0.0})
    daemon.set_setpoint(1.5)
    daemon.arm()
    run_for(daemon, clock, 4.0)
    daemon.set_setpoint(0.0)  # the proportional term asks for a negative moment
    snapshots = run_for(daemon, clock, 0.5)
    pulled = [s for s in snapshots if s.saturation == "u >= 0"]
    assert pulled and all(s.u == 0.0 and s.u_terms["proportional"] < 0 for s in pulled)


def test_the_energy_shaping_estimate_tracks_the_applied_input() -> None:
    daemon, _, clock = make()
    daemon.set_controller("energy_shaping", {"kv": 1e-3, "kp": 1e-5, "km": 20.0, "alpha": 10.0})
    daemon.set_setpoint(2.4)
    daemon.arm()
    at_10 = run_for(daemon, clock, 5.0)[-1]
    at_20 = run_for(daemon, clock, 3.0)[-1]
    assert at_10.saturation == at_20.saturation == "pressure limit"
    assert np.isfinite(at_20.u) and at_20.u == pytest.approx(at_10.u, rel=1e-2)
