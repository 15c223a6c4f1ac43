"""What the fuzz found: a disturbance the API accepts could wreck the simulated plant for good.

`PUT /api/sim/disturbance` takes any finite value. A tip moment of 0.1 N m (or a tip force of
3 N, or gravity of 1e4 m/s^2) drives the simulated arm to non-finite angles within a few ticks;
the loop faults and vents, as it should, but the plant's state stays NaN: removing the
disturbance, disarming and arming again faulted again, until the daemon restarted. Now the
simulated rig notices the divergence, faults saying so, and starts again from rest.
"""

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from labd.daemon import Settings
from labd.daemon.testing import in_process_app

TOKEN = "disturbance-token"


@pytest.fixture
async def api(tmp_path: Path) -> AsyncIterator[httpx.AsyncClient]:
    app = in_process_app(Settings(token=TOKEN, data_dir=tmp_path, viz=False))
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://localhost",
                                     headers={"Authorization": f"Bearer {TOKEN}"}) as client:
            yield client


async def settled(api: httpx.AsyncClient, timeout_s: float = 5.0) -> dict[str, Any]:
    """The status once arming has ended (RUNNING or FAULT)."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        status: dict[str, Any] = (await api.get("/api/status")).json()
        if status["state"] != "ARMED":
            return status
        assert asyncio.get_running_loop().time() < deadline, status
        await asyncio.sleep(0.02)


async def test_a_disturbance_is_refused_or_the_simulation_recovers_once_it_is_removed(
        api) -> None:
    reply = await api.put("/api/sim/disturbance", json={"kind": "tip_moment", "value": 0.1})
    if reply.status_code == 422:
        return  # refused, saying why: the plant was never at risk
    assert reply.status_code == 200, reply.text
    assert (await api.post("/api/arm")).status_code == 200
    await settled(api)
    assert (await api.put("/api/sim/disturbance", json={"kind": "none"})).status_code == 200
    await api.post("/api/disarm")
    assert (await api.post("/api/arm")).status_code == 200
    status = await settled(api)
    assert status["state"] == "RUNNING", status["fault"]
