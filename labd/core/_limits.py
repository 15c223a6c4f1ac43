"""Physical bounds on what a user may ask the simulated plant to feel."""

from __future__ import annotations

import math

#: The largest |value| of each kind: far beyond what a 30 mm silicone segment survives (the
#: paper's loads are mN and mN m; amplified gravity reaches 10 g), and far below what turns
#: the plant's arithmetic into overflow.
DISTURBANCE_LIMITS: dict[str, tuple[float, str]] = {
    "tip_moment": (10.0, "N m"), "tip_force": (100.0, "N"), "gravity": (1000.0, "m/s^2"),
}


def disturbance_value_problem(kind: str, value: float) -> str | None:
    """Why ``value`` cannot be a disturbance of ``kind``, or ``None`` when it can."""
    if not math.isfinite(value):
        return "disturbance value must be finite"
    if kind == "gravity" and value < 0:
        return "gravity value is an acceleration magnitude; use mounting for sign"
    limit = DISTURBANCE_LIMITS.get(kind)
    if limit is not None and abs(value) > limit[0]:
        return f"a {kind} of {value:g} {limit[1]} is beyond |{limit[0]:g}| {limit[1]}"
    return None
