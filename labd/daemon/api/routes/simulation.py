"""The simulated (or emulated) plant's load: ``PUT /api/sim/disturbance``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from labd.daemon.api.routes._common import PortDep, TokenDep, ask
from labd.daemon.channel import DisturbanceRequest, DisturbanceUpdate

router = APIRouter(tags=["simulation"])


@router.put("/api/sim/disturbance")
async def put_disturbance(body: DisturbanceUpdate, request: Request, link: PortDep,
                          _: TokenDep) -> Any:
    """Attach or remove a disturbance on the simulated plant (a tip mass, say)."""
    return await ask(link, DisturbanceRequest(args=body), request)
