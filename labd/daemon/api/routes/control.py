"""The loop's goal and law: ``PUT /api/setpoint``, ``PUT /api/controller``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from labd.daemon.api.routes._common import PortDep, TokenDep, ask
from labd.daemon.channel import ControllerRequest, ControllerUpdate, SetpointRequest, SetpointUpdate

router = APIRouter(tags=["control"])


@router.put("/api/setpoint")
async def put_setpoint(body: SetpointUpdate, request: Request, link: PortDep,
                       _: TokenDep) -> Any:
    """Set theta_d (and optionally the bending plane and a ramp)."""
    return await ask(link, SetpointRequest(args=body), request)


@router.put("/api/controller")
async def put_controller(body: ControllerUpdate, request: Request, link: PortDep,
                         _: TokenDep) -> Any:
    """Switch the law or its gains; the reply lists stability warnings."""
    return await ask(link, ControllerRequest(args=body), request)
