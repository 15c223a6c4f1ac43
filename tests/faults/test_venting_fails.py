"""In virtual time: a rig that cannot be told to vent never stops the loop or the e-stop.

(The board's port gone is such a rig: its watchdog vents the chambers; see test_board_faults.)
"""

from __future__ import annotations

from typing import cast

from clocks import VirtualClock

from labd.daemon import State
from labd.daemon.control import Daemon
from labd.profiles import load_profile
from labd.rig import VENTED, Actuation, SimRig, build_rig

PERIOD = 0.025


class UnventableRig(SimRig):
    """A simulated plant whose actuators stop listening when ``broken``."""

    broken = False

    def vent(self) -> Actuation:
        if self.broken:
            raise ConnectionError("the actuators' port is gone")
        return super().vent()


def test_a_failing_vent_leaves_the_loop_ticking_and_the_estop_latching() -> None:
    clock = VirtualClock()
    profile = load_profile("sim")
    rig = build_rig(profile, start_s=clock.now)
    assert isinstance(rig, SimRig)
    rig.__class__ = UnventableRig  # as tests/daemon/test_loop.py's LossyRig
    unventable = cast(UnventableRig, rig)
    daemon = Daemon(profile, rig, clock=clock)
    daemon.set_setpoint(0.5)
    daemon.arm("test")
    for _ in range(40):
        clock.now += PERIOD
        daemon.tick(clock.now, clock.now)
    assert daemon.state is State.RUNNING
    unventable.broken = True
    assert daemon.estop("test") is State.ESTOP  # answered, not raised
    for _ in range(10):  # every tick outside RUNNING vents: each fails, none raises
        clock.now += PERIOD
        daemon.tick(clock.now, clock.now)
    assert daemon.state is State.ESTOP and daemon.stats.ticks == 50
    assert daemon.command == (0.0, VENTED)
    unventable.broken = False
    assert daemon.reset_estop("test") is State.IDLE
    daemon.arm("test")
    clock.now += PERIOD
    daemon.tick(clock.now, clock.now)
    assert daemon.state is State.RUNNING
