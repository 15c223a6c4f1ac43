"""The emulated profile's tip mass works: the plant behind the emulators takes a disturbance
through the bench process's command channel, and the daemon's loop feels it."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from labd.daemon import Settings
from labd.daemon.testing import in_process_app
from labd.emulators import BenchProcess
from labd.profiles import load_profile

TOKEN = "tip-mass-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
G = 9.81


async def test_the_bench_process_takes_a_disturbance_and_refuses_a_bad_one() -> None:
    bench = BenchProcess(load_profile("emulated"))
    await bench.start()
    try:
        answer = await bench.set_disturbance("tip_force", -0.005 * G, onset_in_s=0.5)
        load = answer["disturbance"]
        assert load["kind"] == "tip_force" and load["value"] == pytest.approx(-0.005 * G)
        assert load["onset_s"] >= 0.5  # in plant time: from now on the bench's clock
        with pytest.raises(ValueError, match="unknown disturbance kind"):
            await bench.set_disturbance("anvil", 1.0)
        again = await bench.set_disturbance("none", 0.0)  # still answering after a refusal
        assert again["disturbance"]["kind"] == "none"
    finally:
        await bench.stop()
    with pytest.raises(RuntimeError, match="not running"):
        await bench.set_disturbance("none", 0.0)


@pytest.fixture
async def emulated(tmp_path: Path) -> AsyncIterator[httpx.AsyncClient]:
    settings = Settings(token=TOKEN, data_dir=tmp_path, viz=False, profile="emulated")
    app = in_process_app(settings)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://localhost") as client:
            yield client


async def theta_when(api: httpx.AsyncClient, predicate: Any, timeout_s: float = 15.0) -> float:
    """The measured theta once ``predicate(theta)`` holds for ten status polls in a row."""
    loop = asyncio.get_running_loop()
    deadline, streak = loop.time() + timeout_s, 0
    while True:
        theta = (await api.get("/api/status")).json()["measurement"]["theta_rad"]
        streak = streak + 1 if theta is not None and predicate(theta) else 0
        if streak >= 10:
            return float(theta)
        assert loop.time() < deadline, f"theta stayed at {theta}"
        await asyncio.sleep(0.05)


async def test_a_load_on_the_emulated_profile_bends_the_emulated_plant(
    emulated: httpx.AsyncClient,
) -> None:
    # Vented (IDLE), so that nothing but the load moves it; the tracker still measures.
    api = emulated
    status = (await api.get("/api/status")).json()
    assert status["simulated"] is True and status["state"] == "IDLE"
    await theta_when(api, lambda theta: theta < 0.02)
    reply = await api.put("/api/sim/disturbance", headers=AUTH,
                          json={"kind": "gravity", "value": G})  # robot horizontal
    assert reply.status_code == 200, reply.text
    assert (await api.get("/api/status")).json()["disturbance"]["kind"] == "gravity"
    # The model's statics: gravity bends the vented prototype by 0.057 rad.
    sagged = await theta_when(api, lambda theta: theta > 0.04)
    assert sagged == pytest.approx(0.057, abs=0.015)
    # The dashboard's tip mass: 20 g with the robot pointing up buckles it, and holding a
    # setpoint would need the chambers to pull; the daemon says so.
    reply = await api.put("/api/sim/disturbance", headers=AUTH,
                          json={"kind": "tip_force", "value": -0.020 * G})
    assert reply.status_code == 200, reply.text
    await api.put("/api/setpoint", headers=AUTH, json={"theta_rad": 0.5})
    warnings = (await api.get("/api/status")).json()["setpoint"]["warnings"]
    assert any("pulling moment" in w and "tip_force" in w for w in warnings)
