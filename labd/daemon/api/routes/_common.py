"""What every router needs: the port to the control side, the token check, who is asking."""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, WebSocket
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from labd.daemon.api._link import ControlRefused, ControlUnavailable
from labd.daemon.channel import ControlPort
from labd.daemon.channel import Request as ControlRequest

_bearer = HTTPBearer(auto_error=False)


def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Refuse (401) a request without the session's bearer token."""
    supplied = credentials.credentials if credentials is not None else ""
    if not hmac.compare_digest(supplied.encode(), request.app.state.settings.token.encode()):
        raise HTTPException(status_code=401, detail="missing or wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})


def port_of(request: Request) -> ControlPort:
    """The app's port to the control side (``create_app``'s ``port``)."""
    port: ControlPort = request.app.state.port
    return port


TokenDep = Annotated[None, Depends(require_token)]
PortDep = Annotated[ControlPort, Depends(port_of)]


def client_of(request: Request | WebSocket) -> str:
    """Who asks, for the event log: the ``X-Labd-Client`` name and the peer's address."""
    named = request.headers.get("x-labd-client", "")[:64]
    peer = f"{request.client.host}:{request.client.port}" if request.client else "unknown"
    return f"{named} ({peer})" if named else peer


async def ask(port: ControlPort, control_request: ControlRequest, request: Request) -> Any:
    """The control side's result, or the HTTP error its refusal or absence means."""
    try:
        return await port.request(control_request, client_of(request))
    except ControlRefused as exc:
        raise HTTPException(status_code=exc.status, detail=exc.detail) from exc
    except ControlUnavailable as exc:
        raise HTTPException(status_code=503, detail=str(exc)) from exc
