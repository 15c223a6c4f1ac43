"""Law settings that are not gains: where (29)'s estimate xi starts at arming.

``"bumpless"`` (the default) starts xi at the measured rest pose's balance; ``"zero"`` at 0,
which with ``alpha = 0`` is (29) without its compensation term (the paper's "u~ = 0").
"""

import math

import httpx
import numpy as np
import pytest
from clocks import VirtualClock

from labd.control import CompactController
from labd.core import Measurement, Reference
from labd.daemon import Settings, State
from labd.daemon.control import DEFAULT_CONTROLLER, ControllerRejected, Daemon
from labd.daemon.testing import in_process_app
from labd.model import Disturbance
from labd.profiles import load_profile
from labd.rig import SimRig, build_rig

PERIOD = 0.025
TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GAINS = dict(DEFAULT_CONTROLLER[1])


def make() -> tuple[Daemon, SimRig, VirtualClock]:
    clock = VirtualClock()
    profile = load_profile("sim")
    rig = build_rig(profile, start_s=clock.now)
    assert isinstance(rig, SimRig)
    # Horizontal, bending up: the links' weight is what xi has to learn.
    rig.set_disturbance(Disturbance("gravity", 9.81, 0.0, "up"))
    return Daemon(profile, rig, clock=clock), rig, clock


def run_for(daemon: Daemon, clock: VirtualClock, seconds: float) -> None:
    for _ in range(round(seconds / PERIOD)):
        clock.now += PERIOD
        daemon.tick(clock.now, clock.now)


def first_running_tick(daemon: Daemon, rig: SimRig, clock: VirtualClock) -> float:
    """Arm from rest and return the first RUNNING tick's commanded u; vented until then."""
    daemon.set_setpoint(math.pi / 6)
    run_for(daemon, clock, 1.0)  # settle vented under the weight
    daemon.arm("test")
    while daemon.state is not State.RUNNING:
        assert daemon.state is State.ARMED
        assert rig._target.max() == 0.0  # nothing pressurises before RUNNING
        run_for(daemon, clock, PERIOD)
    assert daemon.last is not None
    return daemon.last.u


@pytest.mark.parametrize("start", ["bumpless", "zero"])
def test_the_first_output_is_the_law_at_the_measured_state_with_xi_where_it_starts(
        start: str) -> None:
    daemon, rig, clock = make()
    daemon.set_controller("compact", GAINS, settings={"estimate_start": start})
    assert daemon.controller.settings() == {"estimate_start": start}
    u = first_running_tick(daemon, rig, clock)
    snapshot = daemon.last
    assert snapshot is not None
    law = daemon.controller
    assert isinstance(law, CompactController)
    measured = Measurement(theta=snapshot.theta, theta_dot=snapshot.theta_dot)
    xi = 0.0 if start == "zero" else -law.k / law.n * measured.theta  # vented: u_applied = 0
    expected = law.output(np.array([xi]), measured, Reference(math.pi / 6)).u
    assert u == pytest.approx(max(expected, 0.0), rel=1e-9, abs=1e-15)  # clipped by u >= 0
    assert snapshot.estimate == pytest.approx(xi, abs=1e-15)


def test_without_compensation_theta_stops_short_by_the_weight_over_kp_km() -> None:
    daemon, rig, clock = make()
    daemon.set_controller("compact", {**GAINS, "alpha": 0.0},
                          settings={"estimate_start": "zero"})
    first_running_tick(daemon, rig, clock)
    run_for(daemon, clock, 6.0)
    held = daemon.last
    assert held is not None and held.estimate == 0.0  # u~ = 0 throughout
    # With the compensation on, xi learns the weight and theta reaches the setpoint.
    daemon.disarm("test")
    daemon.set_controller("compact", GAINS, settings={"estimate_start": "zero"})
    first_running_tick(daemon, rig, clock)
    run_for(daemon, clock, 6.0)
    compensated = daemon.last
    assert compensated is not None and compensated.estimate is not None
    assert compensated.theta == pytest.approx(math.pi / 6, abs=0.02)
    # (29) at rest without u~: kp km (theta_d - theta) balances the mean weight G+ d.
    shortfall = compensated.estimate / (GAINS["kp"] * GAINS["km"])
    assert math.pi / 6 - held.theta == pytest.approx(shortfall, rel=0.15)
    assert shortfall > 0.2  # "a large error": more than a third of pi/6


@pytest.mark.parametrize(("kind", "gains", "settings", "field"), [
    ("compact", GAINS, {"estimate_start": "warm"}, "settings.estimate_start"),
    ("compact", GAINS, {"xi0": "zero"}, "settings.xi0"),
    ("pid", {"Kp": 2e-4, "Kv": 5e-5, "Ki": 1e-2}, {"estimate_start": "zero"},
     "settings.estimate_start"),
])
def test_bad_settings_are_refused_and_change_nothing(kind, gains, settings, field) -> None:
    daemon, _, _ = make()
    before = daemon.controller
    with pytest.raises(ControllerRejected) as refused:
        daemon.set_controller(kind, gains, settings=settings)
    assert refused.value.field == field
    assert daemon.controller is before and before.settings() == {"estimate_start": "bumpless"}


async def test_the_rest_api_sets_and_reports_the_setting_and_refuses_a_bad_one(tmp_path) -> None:
    app = in_process_app(Settings(token=TOKEN, data_dir=tmp_path, viz=False))
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://localhost") as api:
            status = (await api.get("/api/status")).json()
            assert status["controller"]["settings"] == {"estimate_start": "bumpless"}
            reply = await api.put("/api/controller", headers=AUTH, json={
                "kind": "compact", "gains": GAINS, "settings": {"estimate_start": "zero"}})
            assert reply.status_code == 200, reply.text
            assert reply.json()["controller"]["settings"] == {"estimate_start": "zero"}
            before = (await api.get("/api/status")).json()["controller"]
            for settings, field in (({"estimate_start": "later"}, "settings.estimate_start"),
                                    ({"estimate_start": 0}, "settings.estimate_start")):
                reply = await api.put("/api/controller", headers=AUTH, json={
                    "kind": "compact", "gains": {**GAINS, "alpha": 1.0}, "settings": settings})
                assert reply.status_code == 422, reply.text
                assert field in reply.text
                assert (await api.get("/api/status")).json()["controller"] == before
