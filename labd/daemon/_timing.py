"""Rolling timing statistics: p50, p99 and max over the last minute of ticks."""

from __future__ import annotations

from collections import deque

import numpy as np


class RollingStats:
    """The last ``size`` samples (ms), with the all-time maximum kept separately."""

    def __init__(self, size: int = 2400) -> None:
        self._values: deque[float] = deque(maxlen=size)
        self.maximum = 0.0

    def add(self, value_ms: float) -> None:
        """Record one value [ms]."""
        self._values.append(value_ms)
        self.maximum = max(self.maximum, value_ms)

    def summary(self) -> dict[str, float]:
        """``{"p50", "p99", "max"}`` [ms]; zeros before the first sample."""
        if not self._values:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        p50, p99 = np.percentile(np.fromiter(self._values, dtype=np.float64), [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": self.maximum}

    def reset(self) -> None:
        """Forget everything."""
        self._values.clear()
        self.maximum = 0.0
