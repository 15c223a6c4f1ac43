"""The loop and its state machine in virtual time: ``tick`` is called with a fake clock."""

import asyncio
import math
import time
from typing import Any

import numpy as np
import pytest
from clocks import VirtualClock

from labd.control import ControlOutput, PIDController
from labd.core import Measurement, Reference
from labd.daemon import Snapshot, State
from labd.daemon.control import (
    DEFAULT_CONTROLLER,
    ControllerRejected,
    Daemon,
    TransitionRefused,
    build_controller,
)
from labd.profiles import load_profile
from labd.rig import RigSample, SimRig, build_rig

PERIOD = 0.025


def make(rig_factory=None) -> tuple[Daemon, SimRig, VirtualClock]:
    clock = VirtualClock()
    profile = load_profile("sim")
    rig = build_rig(profile, start_s=clock.now) if rig_factory is None else rig_factory(profile)
    assert isinstance(rig, SimRig)
    return Daemon(profile, rig, clock=clock), rig, clock


def run_for(daemon: Daemon, clock: VirtualClock, seconds: float) -> None:
    for _ in range(round(seconds / PERIOD)):
        clock.now += PERIOD
        daemon.tick(clock.now, clock.now)


def running(daemon: Daemon, clock: VirtualClock) -> None:
    daemon.arm("test")
    run_for(daemon, clock, PERIOD)
    assert daemon.state is State.RUNNING


def test_arm_runs_and_reaches_the_setpoint_then_disarm_vents() -> None:
    daemon, rig, clock = make()
    daemon.set_setpoint(math.pi / 2)
    running(daemon, clock)
    run_for(daemon, clock, 6.0)
    assert daemon.last is not None
    assert daemon.last.theta == pytest.approx(math.pi / 2, abs=0.03)
    assert max(daemon.last.pressures_bar) > 0.5
    daemon.disarm("test")
    assert daemon.state is State.IDLE
    run_for(daemon, clock, 1.0)
    assert rig.pressures_bar.max() < 1e-6  # vented, and the regulators emptied
    assert daemon.last.pressures_bar == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("state", ["IDLE", "ARMED", "RUNNING", "FAULT", "ESTOP"])
def test_estop_from_every_state_vents_at_once_and_latches(state: str) -> None:
    daemon, rig, clock = make()
    daemon.set_setpoint(1.0)
    if state != "IDLE":
        daemon.arm()
    if state in ("RUNNING", "FAULT", "ESTOP"):
        run_for(daemon, clock, 1.0)
    if state == "FAULT":
        daemon.safety.enter_fault("test fault")
    if state == "ESTOP":
        daemon.estop()
    assert daemon.state.value == state
    daemon.estop("test")
    assert daemon.state is State.ESTOP
    assert not rig._target.any()  # the command is zero before any further tick
    run_for(daemon, clock, 0.5)
    assert daemon.state is State.ESTOP  # latched
    with pytest.raises(TransitionRefused):
        daemon.arm()
    daemon.reset_estop()
    assert daemon.state is State.IDLE  # never straight back to actuation


def test_refused_transitions_say_why_and_change_nothing() -> None:
    daemon, _, clock = make()
    with pytest.raises(TransitionRefused, match="IDLE"):
        daemon.disarm()
    with pytest.raises(TransitionRefused, match="nothing to reset"):
        daemon.reset_estop()
    running(daemon, clock)
    with pytest.raises(TransitionRefused, match="RUNNING"):
        daemon.arm()
    assert daemon.state is State.RUNNING


@pytest.mark.parametrize("state", [State.IDLE, State.ARMED, State.ESTOP, State.FAULT])
def test_nothing_pressurises_outside_running(state: State) -> None:
    daemon, rig, clock = make()
    daemon.set_setpoint(1.0)
    daemon.state = state  # forced: even a state reached by a bug must not actuate
    if state is State.ARMED:
        daemon.safety.armed_s = clock.now
        daemon.rig.arm_ready = lambda: False  # type: ignore[method-assign]
    run_for(daemon, clock, 0.5)
    assert daemon.state is state
    assert not rig._target.any() and daemon.last is not None
    assert daemon.last.pressures_bar == (0.0, 0.0, 0.0)


class LossyRig(SimRig):
    """A simulated plant whose tracker can go silent."""

    silent = False

    def read(self) -> RigSample | None:
        sample = super().read()
        if self.silent and sample is not None:
            return RigSample(received_s=sample.received_s - 10.0, theta=sample.theta, phi=0.0)
        return sample


def lossy(profile):
    rig = build_rig(profile, start_s=100.0)
    assert isinstance(rig, SimRig)
    rig.__class__ = LossyRig
    return rig


def test_tracker_loss_faults_and_vents_with_the_reason() -> None:
    daemon, rig, clock = make(lossy)
    daemon.set_setpoint(1.0)
    running(daemon, clock)
    run_for(daemon, clock, 1.0)
    rig.silent = True  # type: ignore[attr-defined]
    run_for(daemon, clock, 2 * PERIOD)
    assert daemon.state is State.RUNNING  # one or two lost frames are ridden out
    run_for(daemon, clock, PERIOD)
    assert daemon.state is State.FAULT
    assert daemon.fault is not None and "tracker" in daemon.fault
    assert not rig._target.any()
    rig.silent = False  # type: ignore[attr-defined]
    run_for(daemon, clock, 0.5)
    assert daemon.state is State.FAULT  # recovery needs an explicit disarm and re-arm
    daemon.disarm()
    running(daemon, clock)


class BrokenLaw(PIDController):
    def output(self, x, measurement, reference) -> ControlOutput:
        return ControlOutput(u=math.nan)


def test_a_non_finite_command_is_a_fault_not_an_actuation() -> None:
    daemon, rig, clock = make()
    running(daemon, clock)
    daemon.law.controller = BrokenLaw(Kp=0.0, Kv=0.0, Ki=0.0)  # past the checks of set_controller
    run_for(daemon, clock, PERIOD)
    assert daemon.state is State.FAULT and "non-finite" in (daemon.fault or "")
    assert not rig._target.any()


def test_rearming_is_bumpless() -> None:
    daemon, _, clock = make()
    daemon.set_setpoint(1.0)
    running(daemon, clock)
    run_for(daemon, clock, 3.0)
    daemon.disarm()
    run_for(daemon, clock, 0.2)
    daemon.arm()
    run_for(daemon, clock, PERIOD)
    first = daemon.last
    assert first is not None and daemon.state is State.RUNNING
    # The law restarted from the measured state with the chambers vented: its first command
    # is what a brand-new law gives there, not one carrying the old run's integral.
    fresh = build_controller(*DEFAULT_CONTROLLER, daemon.chain, full_state=False)
    measured = Measurement(theta=first.theta, theta_dot=first.theta_dot)
    fresh.reset(measured, u_applied=0.0)
    expected = fresh.output(fresh.state, measured, Reference(1.0)).u
    assert first.u == pytest.approx(expected, rel=1e-9)


def test_bad_gains_are_refused_and_leave_the_controller_as_it_was() -> None:
    daemon, _, _ = make()
    before = daemon.controller
    with pytest.raises(ControllerRejected) as refused:
        daemon.set_controller("pid", {"Kp": 1.0, "Kv": 0.1, "Ki": 1.0, "Kd": 3.0})
    assert refused.value.field == "gains.Kd"
    daemon.rig.joints = 0  # a rig that measures only the tip, as on the bench
    with pytest.raises(ControllerRejected, match="full state"):
        daemon.set_controller("energy_shaping", {"kv": 1, "kp": 1, "km": 1, "alpha": 1})
    assert daemon.controller is before


def test_gain_changes_report_the_papers_stability_conditions() -> None:
    daemon, _, _ = make()
    ok = daemon.set_controller("compact", {"kv": 1e-3, "kp": 1e-5, "km": 20, "alpha": 10,
                                           "n": 3})
    assert ok == []
    warned = daemon.set_controller("compact", {"kv": 1e-3, "kp": 1e-5, "km": 20, "alpha": 0.2,
                                               "n": 3})
    assert warned and "Corollary 1" in warned[0]


def test_switching_law_while_running_is_bumpless() -> None:
    daemon, _, clock = make()
    daemon.set_setpoint(1.0)
    running(daemon, clock)
    run_for(daemon, clock, 3.0)
    u_before = daemon.last.u if daemon.last else 0.0
    daemon.set_controller("compact", {"kv": 1e-3, "kp": 2.5e-5, "km": 20, "alpha": 20, "n": 3})
    run_for(daemon, clock, PERIOD)
    assert daemon.last is not None
    assert daemon.last.u == pytest.approx(u_before, rel=0.05)
    assert np.isfinite(daemon.last.u)


class JumpingClock:
    """Real time plus an offset a test can jump: a stall of the loop, without waiting it out."""

    def __init__(self) -> None:
        self.offset = 0.0

    def __call__(self) -> float:
        return time.monotonic() + self.offset


async def test_a_stalled_loop_counts_its_missed_ticks_records_them_and_does_not_burst() -> None:
    clock = JumpingClock()
    profile = load_profile("sim")
    events: list[tuple[str, dict[str, Any]]] = []
    daemon = Daemon(profile, build_rig(profile, start_s=clock()), clock=clock,
                    on_event=lambda kind, detail, client: events.append((kind, detail)))
    ticks: list[float] = []
    finished = asyncio.Event()

    class Stall:
        def publish(self, snapshot: Snapshot) -> None:
            ticks.append(snapshot.t)
            if len(ticks) == 5:
                clock.offset += 0.1  # this tick "took" 100 ms: four periods
            if len(ticks) == 10:
                daemon.stop()
                finished.set()

    daemon.subscribers.append(Stall())
    loop = asyncio.create_task(daemon.run())
    await asyncio.wait_for(finished.wait(), 10)
    await loop
    overruns = [detail for kind, detail in events if kind == "overrun"]
    assert daemon.stats.overruns == 3  # the tick due 25 ms later is late by 75 ms and more
    assert overruns == [{"missed_ticks": 3, "late_ms": pytest.approx(75.0, abs=20.0)}]
    # Missed cycles are skipped, not run back to back: the ticks after the stall keep time.
    gaps = np.diff(ticks)
    assert gaps[4] > 0.1
    assert np.all(gaps[5:] > 0.5 * PERIOD)


@pytest.mark.parametrize("law", ["compact", "pid"])
def test_a_rehearsed_tick_commands_and_measures_exactly_what_an_unrehearsed_one_does(
    law: str,
) -> None:
    # The loop rehearses every tick just before its deadline to warm the caches:
    # two twins, one rehearsed (twice) before each tick, must stay identical to the bit,
    # through a setpoint ramp, a disturbance's onset inside a tick, and the slew limit.
    from labd.model import Disturbance

    twins = [make(), make()]
    for daemon, _rig, clock in twins:
        if law == "pid":
            daemon.set_controller("pid", {"Kp": 2e-4, "Kv": 0.0, "Ki": 2e-3})
        daemon.set_setpoint(0.7, ramp_s=0.5)
        running(daemon, clock)
    history: list[list[tuple[Any, ...]]] = [[], []]
    for k in range(160):
        for index, (daemon, rig, clock) in enumerate(twins):
            clock.now += PERIOD
            if k == 60:
                rig.set_disturbance(Disturbance("tip_moment", 4e-4,
                                                rig.plant_time_s(clock.now) + 0.01))
            if k == 100:
                daemon.set_setpoint(0.3)
            if index == 1:
                daemon.rehearse(clock.now)
                daemon.rehearse(clock.now)
            s = daemon.tick(clock.now, clock.now)
            history[index].append((s.state, s.theta, s.theta_dot, s.u, s.u_applied,
                                   s.pressures_bar, s.estimate, s.q, s.saturation))
    assert history[0] == history[1]
    assert twins[0][0].state is State.RUNNING, twins[0][0].fault
    assert len({row[5] for row in history[0]}) > 100  # the command really moved


def test_the_sim_plant_stepped_between_ticks_gives_the_tick_what_it_would_compute() -> None:
    # The loop steps the sim plant right after a tick, under the command just written, and
    # the next tick only adopts it (the tick's compute is then the daemon's own,
    # as on the bench). A twin that steps in the tick must stay identical to the bit,
    # through an e-stop between ticks (which must win over the step computed ahead), a
    # re-arm, a disturbance, a tip mass and a late tick (deadline jumped: nothing to adopt).
    from labd.model import Disturbance

    twins = [make(), make()]
    for daemon, _rig, clock in twins:
        daemon.set_setpoint(0.7, ramp_s=0.5)
        running(daemon, clock)
    history: list[list[tuple[Any, ...]]] = [[], []]
    for k in range(220):
        for index, (daemon, rig, clock) in enumerate(twins):
            clock.now += PERIOD * (3 if k == 150 else 1)
            if k == 60:
                rig.set_disturbance(Disturbance("tip_moment", 4e-4,
                                                rig.plant_time_s(clock.now) + 0.01))
            if k == 90:
                rig.set_tip_mass(0.002)
            s = daemon.tick(clock.now, clock.now)
            if index == 1:
                assert rig.prepare(clock.now + PERIOD)
                if k == 120:
                    daemon.estop("test")  # between ticks, after the plant's step ahead
            elif k == 120:
                daemon.estop("test")
            if k == 125:
                daemon.reset_estop("test")
                daemon.arm("test")
            history[index].append((s.state, s.theta, s.theta_dot, s.u, s.u_applied,
                                   s.pressures_bar, s.estimate, s.q, s.saturation))
    assert history[0] == history[1]
    assert twins[0][0].state is State.RUNNING, twins[0][0].fault
    assert [row[0] for row in history[0]][121:126] == [State.ESTOP] * 5
    assert twins[0][1].steps_adopted == 0
    # All but the ticks after a change between ticks (e-stop, disturbance, mass, late tick).
    assert twins[1][1].steps_adopted >= 210
