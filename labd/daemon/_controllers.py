"""Building and checking controllers from a kind and gains by the paper's names."""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from labd.control import Controller, check_stability
from labd.model import Chain, Disturbance
from labd.scenarios import ControllerSection

#: Gains each law accepts (the daemon refuses others).
GAIN_NAMES: dict[str, tuple[str, ...]] = {
    "compact": ("kv", "kp", "km", "alpha", "n", "gamma"),
    "energy_shaping": ("kv", "kp", "km", "alpha", "gamma"),
    "pid": ("Kp", "Kv", "Ki"),
}


class ControllerRejected(ValueError):
    """Gains that cannot make a controller; ``field`` names the offending gain."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def build_controller(
    kind: str, gains: dict[str, float], chain: Chain, *, full_state: bool
) -> Controller:
    """The controller for ``kind`` with ``gains``; the plant model is the profile's chain."""
    if kind not in GAIN_NAMES:
        raise ControllerRejected("kind", f"unknown controller kind {kind!r}")
    unknown = sorted(set(gains) - set(GAIN_NAMES[kind]))
    if unknown:
        raise ControllerRejected(f"gains.{unknown[0]}",
                                 f"the {kind} law has no gain {unknown[0]!r}")
    if kind == "energy_shaping" and not full_state:
        raise ControllerRejected(
            "kind", "law (10)+(26) needs the full state (q, p), which only a simulated plant has; "
            "use the compact law (29) on the bench")
    values: dict[str, Any] = {"kind": kind, **gains}
    if kind == "compact" and "n" in values:
        number = float(values["n"])
        if not number.is_integer():
            raise ControllerRejected("gains.n", "n must be a whole number")
        values["n"] = int(number)
    try:
        section = ControllerSection.model_validate(values)
        return section.build(chain, Disturbance())
    except ValidationError as exc:
        first = exc.errors()[0]
        location = ".".join(str(x) for x in first["loc"])
        field = "kind" if location == "kind" else f"gains.{location}" if location else "gains"
        raise ControllerRejected(field, str(first["msg"]).removeprefix("Value error, ")) from exc
    except ValueError as exc:
        raise ControllerRejected("gains", str(exc)) from exc


def stability_warnings(controller: Controller, chain: Chain, mass_kg: float) -> list[str]:
    """The paper's stability conditions that do not hold, in words."""
    gains = controller.gains()
    kind = controller.kind
    arguments: dict[str, float] = {}
    if kind in ("compact", "energy_shaping"):
        arguments = {k: gains[k] for k in ("kv", "kp", "km", "alpha", "gamma")}
    n = int(gains.get("n", chain.n))
    # The paper evaluates (35) with D0 in N mm s/rad and mT in kg (its 1 < alpha < 21 for
    # D0 = 0.03 and mT = 1.5 g holds only so); labd's profiles are SI.
    D0 = chain.damping * 1e3 if kind == "compact" else chain.damping
    checks = check_stability(kind, k=chain.stiffness, D0=D0, n=n, mT=mass_kg, **arguments)
    return [f"{c.condition}: {c.explanation}" for c in checks if not c.holds]
