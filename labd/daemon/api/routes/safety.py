"""The state machine's commands: arm, disarm, e-stop and its reset."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from labd.daemon.api.routes._common import PortDep, TokenDep, ask
from labd.daemon.channel import ArmRequest, DisarmRequest, EstopRequest, ResetEstopRequest

router = APIRouter(tags=["safety"])


@router.post("/api/arm", summary="IDLE -> ARMED (then RUNNING)")
async def arm(request: Request, link: PortDep, _: TokenDep) -> Any:
    return await ask(link, ArmRequest(), request)


@router.post("/api/disarm", summary="back to IDLE, vented")
async def disarm(request: Request, link: PortDep, _: TokenDep) -> Any:
    return await ask(link, DisarmRequest(), request)


@router.post("/api/estop/reset", summary="ESTOP -> IDLE")
async def reset_estop(request: Request, link: PortDep, _: TokenDep) -> Any:
    return await ask(link, ResetEstopRequest(), request)


@router.post("/api/estop", summary="E-stop: vent now, latch (no token)")
async def estop(request: Request, link: PortDep) -> Any:
    """Ungated: any client, any state."""
    return await ask(link, EstopRequest(), request)
