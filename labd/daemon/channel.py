"""The typed messages of the daemon: REST bodies, and the control channel's framing.

The API process validates each HTTP body with these models; the control process validates the
same models again when a request reaches it over the channel (the channel is local, but the
control process trusts nothing it did not check itself).

The control channel (a Unix domain socket, ``control.sock``) carries one JSON object a line:

- API -> control: ``{"id": 7, "op": "arm", "client": "dashboard (127.0.0.1:5123)", "args": {}}``
  with ``op`` one of :data:`OPS`; lines longer than :data:`MAX_REQUEST_BYTES` close the link.
- control -> API: a reply ``{"reply": 7, "ok": true, "result": {...}, "status": {...}}`` or
  ``{"reply": 7, "ok": false, "error": {"status": 409, "detail": "..."}}``; a status
  ``{"status": {...}}`` five times a second; and, to a subscribed link, every tick's snapshot
  ``{"snapshot": <the telemetry message, verbatim>}``.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, field_validator

__all__ = [
    "MAX_METADATA_BYTES",
    "MAX_REQUEST_BYTES",
    "OPS",
    "SNAPSHOT_PREFIX",
    "ControlPort",
    "ControllerUpdate",
    "DisturbanceUpdate",
    "RunStart",
    "SetpointUpdate",
    "ask_control",
    "control_socket_path",
    "send_estop",
]

#: The user's run metadata as JSON, at most: it is written into every run's metadata.json
#: and the run index, never into the status.
MAX_METADATA_BYTES = 64 * 1024
#: One request line on the control channel (a run start with its metadata is the largest).
MAX_REQUEST_BYTES = 256 * 1024
SNAPSHOT_PREFIX = b'{"snapshot":'

OPS = ("subscribe", "status", "estop", "arm", "disarm", "reset_estop", "setpoint", "controller",
       "disturbance", "run_start", "run_stop")

Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SetpointUpdate(_Strict):
    """``PUT /api/setpoint``."""

    theta_rad: Annotated[float, Field(ge=-math.pi, le=math.pi, allow_inf_nan=False)]
    phi_rad: Annotated[float, Field(ge=-2 * math.pi, le=2 * math.pi,
                                    allow_inf_nan=False)] | None = None
    ramp_s: Annotated[float, Field(ge=0, le=600, allow_inf_nan=False)] = 0.0


class ControllerUpdate(_Strict):
    """``PUT /api/controller``: the law, its gains by the paper's names, and its settings.

    ``settings`` are named choices that are not gains, e.g. ``{"estimate_start": "zero"}``
    for law (29) (the daemon refuses names and values a law does not have).
    """

    kind: Literal["compact", "energy_shaping", "pid", "open_loop"]
    gains: dict[str, Finite] = Field(default_factory=dict)
    settings: dict[str, Annotated[str, Field(max_length=64)]] = Field(default_factory=dict)

    @field_validator("gains", "settings")
    @classmethod
    def _text_names(cls, values: dict[str, Any]) -> dict[str, Any]:
        _require_utf8(values)  # an unknown name (or setting's value) is echoed in the 422
        return values


class DisturbanceUpdate(_Strict):
    """``PUT /api/sim/disturbance``: onset relative to now [s]."""

    kind: Literal["none", "tip_moment", "tip_force", "gravity"]
    value: Finite = 0.0
    onset_s: Annotated[float, Field(ge=0, le=3600, allow_inf_nan=False)] = 0.0
    mounting: Literal["up", "down"] = "up"


MAX_METADATA_DEPTH = 32


def _depth(value: Any) -> int:
    """How deep dicts and lists nest in ``value`` (counted without recursion)."""
    deepest, pending = 0, [(value, 1)]
    while pending:
        item, level = pending.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, level)
            children = item.values() if isinstance(item, dict) else item
            pending.extend((child, level + 1) for child in children)
    return deepest


class RunStart(_Strict):
    """``POST /api/runs``; ``metadata`` nests at most 32 levels, 64 KiB as JSON."""

    note: Annotated[str, Field(max_length=2000)] = ""
    metadata: dict[str, Any] = Field(default_factory=dict)

    @field_validator("metadata")
    @classmethod
    def _bounded(cls, metadata: dict[str, Any]) -> dict[str, Any]:
        # Deeper JSON exhausts the recursion of the run's serialisation (a 500, every time
        # the run is listed).
        if _depth(metadata) > MAX_METADATA_DEPTH:
            raise ValueError(f"nests deeper than {MAX_METADATA_DEPTH} levels")
        _require_utf8(metadata)
        size = len(json.dumps(metadata, ensure_ascii=False).encode())
        if size > MAX_METADATA_BYTES:
            raise ValueError(f"is {size} bytes as JSON; at most {MAX_METADATA_BYTES} "
                             "(put large data in a file of your own and name it here)")
        return metadata


def _require_utf8(value: Any) -> None:
    r"""Raise ValueError unless ``value``'s JSON is UTF-8: no lone surrogate (``"\ud800"``).

    pydantic refuses one in a ``str`` field but not in a dict's keys or in ``Any``; echoed
    back, it made the reply fail to encode (a 500, and for run metadata every later listing).
    """
    try:
        json.dumps(value, ensure_ascii=False).encode()
    except UnicodeEncodeError as exc:
        raise ValueError("holds a lone surrogate (\\ud800-\\udfff), which is not text") from exc


def control_socket_path(data_dir: Path) -> Path:
    """Where the control process of ``data_dir`` listens (``labd estop`` looks there too).

    ``<data_dir>/control.sock``, or a short path under the temporary folder when that one is
    longer than a Unix socket's address allows (108 bytes).
    """
    path = Path(data_dir).absolute() / "control.sock"
    if len(os.fsencode(path)) < 100:
        return path
    import hashlib
    import tempfile

    digest = hashlib.sha256(os.fsencode(path)).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"labd-{os.getuid()}-{digest}.sock"


def ask_control(socket_path: Path, op: str, client: str | None = None,
                timeout_s: float = 2.0) -> dict[str, Any]:
    """One request through the control socket, without asyncio or HTTP; returns the reply.

    Raises ``OSError`` when no control process listens there.
    """
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        sock.connect(str(socket_path))
        sock.sendall(json.dumps({"id": 1, "op": op, "client": client}).encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError("the control process closed the link")
            data += chunk
            # Snapshots are sent only to subscribed links: the first line is the reply.
    reply: dict[str, Any] = json.loads(data.split(b"\n", 1)[0])
    return reply


def send_estop(socket_path: Path, client: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """E-stop through the control socket (``labd estop``); returns the reply."""
    return ask_control(socket_path, "estop", client, timeout_s)


class ControlPort(Protocol):
    """How the API process reaches the control side: requests out; status and telemetry in.

    :class:`labd.daemon.api.ControlLink` is the socket's port (``labd serve``);
    :class:`labd.daemon.testing.InProcessControl` runs the control side in the same process.
    """

    @property
    def connected(self) -> asyncio.Event:
        """Set while requests can be sent."""

    @property
    def connects(self) -> int:
        """How many times the port has (re)connected to a control side."""

    @property
    def status(self) -> dict[str, Any] | None:
        """The newest status the control side sent (``None`` before the first)."""

    async def start(self, on_snapshot: Callable[[str, dict[str, Any]], None] | None = None, *,
                    timeout_s: float = 10.0) -> None:
        """Connect; then every tick's telemetry goes to ``on_snapshot(text, message)``."""

    async def close(self) -> None:
        """Disconnect (and stop a control side the port runs itself)."""

    async def request(self, op: str, args: dict[str, Any] | None = None,
                      client: str | None = None, timeout_s: float = 10.0) -> Any:
        """One request's result; raises ``ControlRefused`` or ``ControlUnavailable``."""

    def merged_status(self) -> dict[str, Any] | None:
        """The newest status, with state and measurement from a newer snapshot if any."""

    def unavailable_reason(self) -> str:
        """Why requests fail now, in words."""
