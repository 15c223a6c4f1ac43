"""A clock that moves only when a test moves it: the loop in virtual time."""

from __future__ import annotations


class VirtualClock:
    """Monotonic time [s] that a test advances by hand (``clock.now += dt``)."""

    def __init__(self, start_s: float = 100.0) -> None:
        self.now = start_s

    def __call__(self) -> float:
        return self.now
