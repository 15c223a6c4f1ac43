"""The API process: REST under /api, telemetry under /ws, the dashboard, the 3D view, figures.

It reaches the control process only through a :class:`ControlPort` (``labd.daemon.channel``):
the socket link in ``labd serve``, an in-process port in tests (``labd.daemon.testing``). It
imports nothing of the control process (``labd.daemon.control``).
"""

from labd.daemon.api._app import MAX_WEBSOCKETS, create_app, served_routes
from labd.daemon.api._link import ControlLink, ControlRefused, ControlUnavailable
from labd.daemon.api._process import run_api_process

__all__ = [
    "MAX_WEBSOCKETS",
    "ControlLink",
    "ControlRefused",
    "ControlUnavailable",
    "create_app",
    "run_api_process",
    "served_routes",
]
