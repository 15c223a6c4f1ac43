"""What the loop publishes once per tick: to the WebSocket, the recorder and the 3D view."""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass, field
from typing import Any


class State(enum.StrEnum):
    """The safety state machine (ARCHITECTURE.md). Chambers are vented everywhere but RUNNING."""

    IDLE = "IDLE"
    ARMED = "ARMED"
    RUNNING = "RUNNING"
    ESTOP = "ESTOP"
    FAULT = "FAULT"


@dataclass(frozen=True)
class Snapshot:
    """One control tick, as it happened.

    Angles in rad, rates in rad/s, ``u`` in N m, pressures in bar, voltages in V, times in s
    since the daemon started (``t``) and milliseconds for the timing figures. ``q`` is the
    simulated plant's joint angles (``None`` on a real or emulated bench, where only the tip
    is measured); ``estimate`` is the active law's disturbance estimate (``None`` if it has
    none); ``estimate_kind`` says which (``"d0"``, ``"mean"`` = G+ d, ``"integral"``).
    ``measured_pressures_bar``: the chambers' pressures as the regulators' monitors report
    them through the board (``None``: not measured; a channel without a monitor is NaN).
    ``u`` is the law's output; ``u_applied`` the moment the commanded pressures make along
    ``phi_d`` (less while saturated); ``saturation`` names the limit that holds the input
    back (``"pressure limit"``, ``"u >= 0"``, ``"slew limit"``...) while it lasts, else ``None``.
    """

    t: float
    tick: int
    state: State
    theta: float
    theta_d: float
    theta_dot: float
    phi: float
    phi_d: float
    u: float
    u_terms: dict[str, float] = field(default_factory=dict)
    pressures_bar: tuple[float, float, float] = (0.0, 0.0, 0.0)
    voltages_v: tuple[float, float, float] = (0.0, 0.0, 0.0)
    estimate: float | None = None
    estimate_kind: str | None = None
    controller: str = ""
    q: tuple[float, ...] | None = None
    disturbance: str = "none"
    period_error_ms: float = 0.0
    compute_ms: float = 0.0
    latency_ms: float = 0.0
    fault: str | None = None
    simulated: bool = True
    measured_pressures_bar: tuple[float, float, float] | None = None
    u_applied: float = 0.0
    saturation: str | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict; non-finite numbers become ``None`` (JSON has no NaN)."""
        message: dict[str, Any] = finite_json(asdict(self))
        return message


def finite_json(value: Any) -> Any:
    """``value`` with non-finite floats as ``None`` and enums as their values (JSON-ready)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    if isinstance(value, enum.Enum):
        return value.value
    return value
