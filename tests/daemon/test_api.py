"""The REST API in-process (httpx over ASGI, with the app's lifespan and its real loop)."""

import asyncio
import math
from collections.abc import AsyncIterator

import httpx
import pytest

from labd.daemon import Settings
from labd.daemon.testing import in_process_app

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

WRITES = [
    ("PUT", "/api/setpoint", {"theta_rad": 0.5}),
    ("PUT", "/api/controller", {"kind": "pid", "gains": {"Kp": 2e-4, "Kv": 0.0, "Ki": 2e-3}}),
    ("POST", "/api/arm", None),
    ("POST", "/api/disarm", None),
    ("POST", "/api/estop/reset", None),
    ("POST", "/api/runs", {"note": "x"}),
    ("POST", "/api/runs/current/stop", None),
    ("PUT", "/api/sim/disturbance", {"kind": "tip_force", "value": -0.03}),
]


@pytest.fixture
async def api(tmp_path) -> AsyncIterator[httpx.AsyncClient]:
    settings = Settings(token=TOKEN, data_dir=tmp_path, viz=False)
    app = in_process_app(settings)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://localhost") as client:
            yield client


async def state(api: httpx.AsyncClient) -> dict:
    reply = await api.get("/api/status")
    assert reply.status_code == 200
    return reply.json()


async def wait_for(api: httpx.AsyncClient, predicate, timeout_s: float = 5.0) -> dict:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        status = await state(api)
        if predicate(status):
            return status
        assert asyncio.get_running_loop().time() < deadline, f"timed out; last {status}"
        await asyncio.sleep(0.05)


async def test_status_has_what_the_dashboard_needs(api) -> None:
    # The sim plant's step runs between ticks, timed apart from the tick's compute.
    status = await wait_for(api, lambda s: s["timing"]["ticks"] > 2
                            and s["timing"].get("plant_step_ms", {}).get("max", 0) > 0)
    for key in ("state", "simulated", "profile", "controller", "setpoint", "measurement",
                "command", "estimate", "timing", "faults", "viz_url"):
        assert key in status
    assert status["state"] == "IDLE" and status["simulated"] is True
    assert status["controller"]["kind"] == "compact"
    for key in ("period_error_ms", "compute_ms", "latency_ms", "plant_step_ms"):
        assert set(status["timing"][key]) == {"p50", "p99", "max"}
    assert (await api.get("/openapi.json")).json()["info"]["title"] == "labd"


@pytest.mark.parametrize(("method", "path", "body"), WRITES)
@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer wrong"}])
async def test_every_write_refuses_a_missing_or_wrong_token(api, method, path, body,
                                                            headers) -> None:
    before = await state(api)
    reply = await api.request(method, path, json=body, headers=headers)
    assert reply.status_code == 401, reply.text
    after = await state(api)
    for key in ("state", "setpoint", "controller", "disturbance", "recording"):
        assert after[key] == before[key]


async def test_estop_needs_no_token_and_latches(api) -> None:
    assert (await api.post("/api/arm", headers=AUTH)).status_code == 200
    reply = await api.post("/api/estop")
    assert reply.status_code == 200 and reply.json()["state"] == "ESTOP"
    assert (await api.post("/api/arm", headers=AUTH)).status_code == 409
    assert (await api.post("/api/estop/reset", headers=AUTH)).json()["state"] == "IDLE"


@pytest.mark.parametrize(
    ("path", "content", "field"),
    [
        ("/api/setpoint", '{"theta_rad": "high"}', "theta_rad"),
        ("/api/setpoint", '{"theta_rad": 99}', "theta_rad"),
        ("/api/setpoint", '{"theta_rad": NaN}', "theta_rad"),
        ("/api/setpoint", '{"theta_rad": 0.3, "speed": 2}', "speed"),
        ("/api/setpoint", '{"theta_rad": 0.3, "ramp_s": -1}', "ramp_s"),
        ("/api/controller", '{"kind": "pid", "gains": {"Kp": 1, "Kv": 0, "Ki": 0, "Kd": 1}}',
         "gains.Kd"),
        ("/api/controller", '{"kind": "magic", "gains": {}}', "kind"),
        ("/api/controller", '{"kind": "pid", "gains": {"Kp": Infinity, "Kv": 0, "Ki": 0}}',
         "gains.Kp"),
        ("/api/sim/disturbance", '{"kind": "tip_force", "value": "heavy"}', "value"),
    ],
)
async def test_bad_input_gets_422_naming_the_field_and_changes_nothing(api, path, content,
                                                                       field) -> None:
    before = await state(api)
    reply = await api.put(path, content=content,
                          headers={**AUTH, "Content-Type": "application/json"})
    assert reply.status_code == 422, reply.text
    assert field in reply.text
    after = await state(api)
    for key in ("state", "setpoint", "controller", "disturbance"):
        assert after[key] == before[key]


async def test_controller_change_replies_with_stability_warnings(api) -> None:
    reply = await api.put("/api/controller", headers=AUTH, json={
        "kind": "compact", "gains": {"kv": 1e-3, "kp": 1e-5, "km": 20, "alpha": 0.1, "n": 3}})
    assert reply.status_code == 200
    assert any("Corollary 1" in w for w in reply.json()["warnings"])
    assert (await state(api))["controller"]["gains"]["alpha"] == 0.1


async def test_arm_step_and_settle_then_attach_a_tip_mass(api) -> None:
    await api.put("/api/setpoint", headers=AUTH, json={"theta_rad": math.pi / 6})
    assert (await api.post("/api/arm", headers=AUTH)).json()["state"] == "ARMED"
    await wait_for(api, lambda s: s["state"] == "RUNNING", 2.0)
    settled = await wait_for(
        api, lambda s: abs(s["measurement"]["theta_rad"] - math.pi / 6) < 0.02, 6.0)
    assert max(settled["command"]["pressures_bar"]) > 0
    reply = await api.put("/api/sim/disturbance", headers=AUTH,
                          json={"kind": "tip_force", "value": -0.03, "onset_s": 0.0})
    assert reply.status_code == 200
    assert (await state(api))["disturbance"]["kind"] == "tip_force"


async def test_a_run_is_recorded_with_its_events(api) -> None:
    reply = await api.post("/api/runs", headers=AUTH, json={"note": "step", "metadata": {"a": 1}})
    assert reply.status_code == 201, reply.text
    run_id = reply.json()["id"]
    assert (await api.post("/api/runs", headers=AUTH, json={})).status_code == 409
    await api.put("/api/setpoint", headers=AUTH, json={"theta_rad": 0.2})
    await api.post("/api/arm", headers=AUTH)
    await wait_for(api, lambda s: s["state"] == "RUNNING", 2.0)
    await asyncio.sleep(0.5)
    stopped = await api.post("/api/runs/current/stop", headers=AUTH)
    assert stopped.status_code == 200
    listed = (await api.get("/api/runs")).json()
    assert [r["id"] for r in listed] == [run_id]
    samples = await api.get(f"/api/runs/{run_id}/files/samples.csv")
    assert samples.status_code == 200 and samples.text.count("\n") > 10
    events = (await api.get(f"/api/runs/{run_id}/files/events.jsonl")).text
    assert '"setpoint"' in events and '"arm"' in events
    assert (await api.get(f"/api/runs/{run_id}/files/../../etc/passwd")).status_code == 404
    assert (await api.get("/api/runs/nope")).status_code == 404


async def test_the_api_docs_load_nothing_from_outside(api) -> None:
    page = (await api.get("/docs")).text
    assert "swagger-ui" in page.lower()
    assert "https://" not in page and "http://" not in page
    for asset in ("swagger-ui-bundle.js", "swagger-ui.css"):
        start = page.index(asset)
        url = page[page.rindex('"', 0, start) + 1: page.index('"', start)]
        assert url.startswith("/"), url
        assert (await api.get(url)).status_code == 200
