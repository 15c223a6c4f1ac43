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

import json
import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

__all__ = [
    "MAX_METADATA_BYTES",
    "MAX_REQUEST_BYTES",
    "OPS",
    "SNAPSHOT_PREFIX",
    "ControllerUpdate",
    "DisturbanceUpdate",
    "RunStart",
    "SetpointUpdate",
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
