"""The tick's parts on their own: the safety state machine, the law runner, the tick statistics."""

from __future__ import annotations

import math
from typing import Any

import pytest

from labd.control import ControlOutput, PIDController
from labd.core import Measurement, Reference
from labd.daemon import State
from labd.daemon.control import LawRunner, SafetyStateMachine, TickStatistics, TransitionRefused
from labd.model import Chain
from labd.profiles import load_profile
from labd.rig import SimRig, build_rig


class Machine:
    """A state machine with its callbacks recorded."""

    def __init__(self, envelope_ticks: int = 3) -> None:
        self.now = 10.0
        self.vents = 0
        self.arm_requests = 0
        self.events: list[tuple[str, dict[str, Any], str | None]] = []
        self.safety = SafetyStateMachine(
            clock=lambda: self.now, started_s=10.0, vent=self._vent,
            request_arm=self._request_arm, event=lambda *e: self.events.append(e),
            envelope_rad=(0.0, 2.0), envelope_ticks=envelope_ticks)

    def _vent(self) -> None:
        self.vents += 1

    def _request_arm(self) -> None:
        self.arm_requests += 1


def test_arming_asks_the_rig_and_a_second_arm_is_refused_changing_nothing() -> None:
    m = Machine()
    assert m.safety.arm("bench") is State.ARMED
    assert m.arm_requests == 1 and m.events[-1] == ("arm", {}, "bench")
    with pytest.raises(TransitionRefused, match="arm needs IDLE"):
        m.safety.arm()
    assert m.safety.state is State.ARMED and m.arm_requests == 1 and len(m.events) == 1


@pytest.mark.parametrize("state", list(State))
def test_estop_vents_from_every_state_and_latches_until_reset(state: State) -> None:
    m = Machine()
    m.safety.state = state
    assert m.safety.estop("operator") is State.ESTOP
    assert m.vents == 1 and m.safety.vented_monotonic_s is not None
    assert m.events[-1] == ("estop", {"from": state.value}, "operator")
    with pytest.raises(TransitionRefused):
        m.safety.arm()
    assert m.safety.reset_estop() is State.IDLE and m.safety.fault is None


def test_a_missing_sample_faults_only_after_ticks_in_a_row_a_device_problem_at_once() -> None:
    m = Machine()
    m.safety.state = State.RUNNING
    m.safety.check_devices("tracker: no new frame", None)
    m.safety.check_devices("tracker: no new frame", None)
    m.safety.check_devices(None, None)  # a good sample starts the count again
    m.safety.check_devices("tracker: no new frame", None)
    m.safety.check_devices("tracker: no new frame", None)
    assert m.safety.state is State.RUNNING and m.vents == 0
    m.safety.check_devices("tracker: no new frame", None)
    assert m.safety.state is State.FAULT and m.safety.fault == "tracker: no new frame (3 ticks)"
    assert m.vents == 1
    other = Machine()
    other.safety.state = State.ARMED
    other.safety.check_devices(None, "board: not acknowledging commands")
    assert other.safety.fault == "board: not acknowledging commands"


def test_nothing_faults_on_lost_devices_while_idle() -> None:
    m = Machine()
    for _ in range(10):
        m.safety.check_devices("tracker: no sample yet", "board: gone")
    assert m.safety.state is State.IDLE and m.vents == 0


def test_the_envelope_faults_after_its_ticks_outside_in_a_row() -> None:
    m = Machine(envelope_ticks=3)
    m.safety.state = State.RUNNING
    for theta in (2.5, 2.5, 1.0, 2.5, 2.5):
        m.safety.check_envelope(theta, 0.0, 2.0)
    assert m.safety.state is State.RUNNING
    m.safety.check_envelope(2.5, 0.0, 2.0)
    assert m.safety.state is State.FAULT and "envelope: theta = 2.5 rad" in (m.safety.fault or "")


def test_arming_that_waits_too_long_is_a_fault_saying_why() -> None:
    m = Machine()
    m.safety.arm()
    m.now += 1.0
    assert not m.safety.arming_timed_out(m.now, "tracker: no sample yet")
    m.now += 1.5
    assert m.safety.arming_timed_out(m.now, "tracker: no sample yet")
    assert m.safety.fault == "arming: not ready after 2 s (tracker: no sample yet)"


def test_only_the_newest_faults_are_kept_each_dated_in_daemon_time() -> None:
    m = Machine()
    for k in range(60):
        m.now = 10.0 + k
        m.safety.enter_fault(f"fault {k}")
    assert len(m.safety.faults) == 50
    assert (m.safety.faults[0].reason, m.safety.faults[0].t) == ("fault 10", 10.0)


def law_runner() -> tuple[LawRunner, SimRig]:
    profile = load_profile("sim")
    rig = build_rig(profile)
    assert isinstance(rig, SimRig)
    return LawRunner(profile, rig, Chain.of_plant(profile.plant)), rig


def test_a_running_tick_commands_pressures_within_the_limits_and_the_slew_limit() -> None:
    runner, _ = law_runner()
    runner.install(PIDController(Kp=1.0, Kv=0.0, Ki=0.0), 1.0, None)
    dt = 0.025
    assert runner.act(0.0, dt, Measurement(theta=0.0, theta_dot=0.0, phi=0.0),
                      Reference(theta_d=1.0), 0.0) is None
    pressures = runner.command.pressures_bar
    assert max(pressures) > 0
    slew = runner.max_slew_bar_per_s
    if slew is not None:
        assert max(pressures) <= slew * dt + 1e-12
    assert all(p <= limit + 1e-12 for p, limit in zip(pressures, runner.limits.max_bar,
                                                       strict=True))
    assert runner.saturation is not None  # a step this large is held back by a limit
    runner.vent()
    assert runner.command.pressures_bar == (0.0, 0.0, 0.0) and runner.u == 0.0
    assert runner.saturation is None


class BrokenLaw(PIDController):
    def output(self, x: Any, measurement: Any, reference: Any) -> ControlOutput:
        return ControlOutput(u=math.nan)


def test_a_non_finite_law_output_is_a_reason_to_fault_and_nothing_is_actuated() -> None:
    runner, _ = law_runner()
    runner.controller = BrokenLaw(Kp=0.0, Kv=0.0, Ki=0.0)
    reason = runner.act(0.0, 0.025, Measurement(theta=0.0, theta_dot=0.0, phi=0.0),
                        Reference(theta_d=1.0), 0.0)
    assert reason is not None and "non-finite" in reason
    assert runner.command.pressures_bar == (0.0, 0.0, 0.0)


def test_tick_statistics_summarise_their_figures_and_the_plant_step_only_when_asked() -> None:
    stats = TickStatistics()
    for ms in (1.0, 2.0, 3.0):
        stats.compute.add(ms)
    summary = stats.summary(plant_step=False)
    assert set(summary) == {"period_error_ms", "compute_ms", "latency_ms"}
    assert summary["compute_ms"]["max"] == 3.0 and summary["compute_ms"]["p50"] == 2.0
    assert "plant_step_ms" in stats.summary(plant_step=True)
