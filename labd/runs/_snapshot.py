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

    @classmethod
    def from_json(cls, message: dict[str, Any]) -> Snapshot:
        """The snapshot a telemetry message (:meth:`to_json`) came from (``None``: NaN).

        The fields the 3D view reads are required; the timing figures, pressures and
        voltages, and ``u_terms`` take their defaults when the message leaves them out.
        """

        def number(value: Any) -> float:
            return float("nan") if value is None else float(value)

        def triple(value: Any) -> tuple[float, float, float] | None:
            if value is None:
                return None
            a, b, c = (number(x) for x in value)
            return (a, b, c)

        q = message.get("q")
        return cls(
            t=number(message["t"]), tick=int(message["tick"]), state=State(message["state"]),
            theta=number(message["theta"]), theta_d=number(message["theta_d"]),
            theta_dot=number(message["theta_dot"]), phi=number(message["phi"]),
            phi_d=number(message["phi_d"]), u=number(message["u"]),
            u_terms={k: number(v) for k, v in (message.get("u_terms") or {}).items()},
            pressures_bar=triple(message.get("pressures_bar")) or (0.0, 0.0, 0.0),
            voltages_v=triple(message.get("voltages_v")) or (0.0, 0.0, 0.0),
            estimate=None if message.get("estimate") is None else float(message["estimate"]),
            estimate_kind=message.get("estimate_kind"), controller=message.get("controller", ""),
            q=None if q is None else tuple(number(x) for x in q),
            disturbance=message.get("disturbance", "none"),
            period_error_ms=number(message.get("period_error_ms", 0.0)),
            compute_ms=number(message.get("compute_ms", 0.0)),
            latency_ms=number(message.get("latency_ms", 0.0)), fault=message.get("fault"),
            simulated=bool(message.get("simulated", True)),
            measured_pressures_bar=triple(message.get("measured_pressures_bar")),
            u_applied=number(message.get("u_applied", 0.0)),
            saturation=message.get("saturation"),
        )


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
