"""Both sides of the daemon in one process: for tests, and for embedding labd in a script.

``in_process_app(settings)`` is the API of ``labd serve`` with its control side running in the
same process and event loop, reached through the same socket and messages as the control
process (:class:`InProcessControl`). Only ``labd serve`` keeps the loop out of reach of the
web server's work.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI

from labd.daemon._settings import Settings
from labd.daemon.api import ControlLink, create_app
from labd.daemon.channel import Request, control_socket_path
from labd.daemon.control import ControlService, Daemon
from labd.profiles import Profile, load_profile

__all__ = ["InProcessControl", "in_process_app"]


class InProcessControl:
    """A :class:`~labd.daemon.channel.ControlPort` that runs its own control side.

    ``start`` opens a :class:`ControlService` (rig, recorder, socket, e-stop door) and starts
    its loop, then connects a :class:`ControlLink` to it; ``close`` undoes both.
    """

    def __init__(self, settings: Settings, profile: Profile | None = None) -> None:
        self.settings = settings
        self.profile = profile if profile is not None else load_profile(settings.profile)
        socket_path = control_socket_path(settings.data_dir)
        self.service = ControlService(settings, self.profile, socket_path=socket_path)
        self.link = ControlLink(socket_path, name=f"api-{os.getpid()}")
        self._opened = False

    @property
    def daemon(self) -> Daemon:
        """The running loop (after ``start``)."""
        daemon = self.service.daemon
        if daemon is None:
            raise RuntimeError("the in-process control side has not started")
        return daemon

    @property
    def connected(self) -> asyncio.Event:
        return self.link.connected

    @property
    def connects(self) -> int:
        return self.link.connects

    @property
    def status(self) -> dict[str, Any] | None:
        return self.link.status

    async def start(self, on_snapshot: Callable[[str, dict[str, Any]], None] | None = None, *,
                    timeout_s: float = 10.0) -> None:
        """Open the control side and start its loop, then connect to it."""
        await self.service.open()  # refused (DataDirLocked...): nothing of it to close
        self._opened = True
        if self.settings.realtime:
            self.service.go_realtime()
        self.service.start_loop()
        await self.link.start(on_snapshot, timeout_s=timeout_s)

    async def close(self) -> None:
        await self.link.close()
        if self._opened:
            self._opened = False
            await self.service.close()

    async def request(self, request: Request, client: str | None = None,
                      timeout_s: float = 10.0) -> Any:
        return await self.link.request(request, client, timeout_s)

    def merged_status(self) -> dict[str, Any] | None:
        return self.link.merged_status()

    def unavailable_reason(self) -> str:
        return self.link.unavailable_reason()


def in_process_app(settings: Settings, profile: Profile | None = None) -> FastAPI:
    """The API for ``settings`` with its control side in this process (``app.state.port``)."""
    profile = profile if profile is not None else load_profile(settings.profile)
    return create_app(settings, InProcessControl(settings, profile), profile)
