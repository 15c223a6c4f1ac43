"""``/ws/telemetry``: every tick's message, fanned out to WebSocket clients and the 3D view."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

from labd.runs import Snapshot
from labd.viz import VizServer

#: Telemetry clients at once (each costs a send per tick); more are refused with a reason.
MAX_WEBSOCKETS = 64

router = APIRouter()


@dataclass
class TelemetryQueue:
    """A per-client bounded queue that drops the oldest message when full."""

    every: int = 1
    queue: asyncio.Queue[str] = field(default_factory=lambda: asyncio.Queue(64))
    dropped: int = 0

    def offer(self, message: str) -> None:
        """Enqueue without waiting; evict the oldest message if the client lags."""
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(message)


class TelemetryHub:
    """Fans each tick's message out to the WebSocket clients and hands it to the 3D view."""

    def __init__(self, max_clients: int = MAX_WEBSOCKETS) -> None:
        self.max_clients = max_clients
        self.clients: list[TelemetryQueue] = []
        self.refused = 0
        self.viz: VizServer | None = None

    def publish(self, text: str, message: dict[str, Any]) -> None:
        """One tick's telemetry message (verbatim and parsed); never blocks."""
        tick = int(message.get("tick", 0))
        for client in self.clients:
            if tick % client.every == 0:
                client.offer(text)
        if self.viz is not None:
            self.viz.publish(Snapshot.from_json(message))


@router.websocket("/ws/telemetry")
async def telemetry(websocket: WebSocket, every: int = 1) -> None:
    """One JSON message per tick (or every N-th); a slow client loses the oldest."""
    hub: TelemetryHub = websocket.app.state.hub
    await websocket.accept()
    if len(hub.clients) >= hub.max_clients:
        hub.refused += 1
        await websocket.close(code=1013, reason=f"labd serves at most {hub.max_clients} "
                              "telemetry clients; try again later")
        return
    client = TelemetryQueue(every=max(1, min(every, 400)))
    hub.clients.append(client)

    async def drain_incoming() -> None:
        # Messages from clients mean nothing; read and drop them (malformed or not).
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return

    reader = asyncio.create_task(drain_incoming())
    try:
        while True:
            getter = asyncio.create_task(client.queue.get())
            done, _ = await asyncio.wait({getter, reader}, return_when=asyncio.FIRST_COMPLETED)
            if reader in done:
                getter.cancel()
                break
            await websocket.send_text(getter.result())
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        reader.cancel()
        hub.clients.remove(client)
