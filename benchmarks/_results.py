"""Every benchmark's result as data: one JSON file per benchmark under benchmarks/results/.

A file holds what the measurement needs to be read again: the command that made it, the
machine, its load before and after, and the figures (a flat mapping of names that carry their
unit to numbers, plus optional ``series`` for a plot). The docs' performance page is generated
from these files, so rerunning a benchmark updates it; nothing is typed in by hand.

    result = Result("integrator")          # notes the load and the time at the start
    ...                                     # measure
    result.write({"lsoda_median_s": 0.2, "labd_median_s": 0.03})
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"
REPOSITORY = Path(__file__).resolve().parent.parent


def machine() -> dict[str, Any]:
    """What the numbers depend on: CPUs, memory, kernel, Python."""
    cpu_model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory_gib = None
    try:
        pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        memory_gib = round(pages / 2**30, 1)
    except (OSError, ValueError):
        pass
    return {
        "cpus": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu_model": cpu_model,
        "memory_gib": memory_gib,
        "system": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
    }


def _git_commit() -> str | None:
    try:
        done = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPOSITORY,
                              capture_output=True, text=True, check=False, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() or None if done.returncode == 0 else None


def spread_ms(prefix: str, samples_s: Sequence[float]) -> dict[str, float]:
    """Median, 99th percentile and maximum of durations in seconds, as ``<prefix>_*_ms``."""
    ordered = sorted(samples_s)
    if not ordered:
        return {}
    p99 = ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]
    middle = len(ordered) // 2
    median = (ordered[middle] if len(ordered) % 2
              else (ordered[middle - 1] + ordered[middle]) / 2)
    return {f"{prefix}_median_ms": 1e3 * median, f"{prefix}_p99_ms": 1e3 * p99,
            f"{prefix}_max_ms": 1e3 * ordered[-1]}


class Result:
    """One benchmark run: started at construction, written once with its figures."""

    def __init__(self, name: str, argv: Sequence[str] | None = None) -> None:
        self.name = name
        self.argv = list(sys.argv if argv is None else argv)
        self.load_before = os.getloadavg()
        self.started_utc = dt.datetime.now(dt.UTC)
        self.started = time.monotonic()

    def command(self) -> str:
        """The command line as a user would type it from the repository's root."""
        script = Path(self.argv[0]).resolve()
        try:
            shown = str(script.relative_to(REPOSITORY))
        except ValueError:
            shown = str(script)
        return shlex.join([".venv/bin/python", shown, *self.argv[1:]])

    def write(self, figures: Mapping[str, Any],
              series: Mapping[str, Mapping[str, Sequence[float]]] | None = None,
              notes: str = "") -> Path:
        """Write ``benchmarks/results/<name>.json`` (replacing the last run's) and say where.

        ``figures``: name -> number or short string; names carry their unit (``_s``, ``_ms``,
        ``_per_s``, ``_ratio``). ``series``: named groups of equal-length lists for a plot
        (e.g. ``{"watchdog_vent_ms": {"emulator": [...], "firmware": [...]}}``).
        """
        RESULTS_DIR.mkdir(parents=True, exist_ok=True)
        record = {
            "benchmark": self.name,
            "command": self.command(),
            "machine": machine(),
            "load_before": [round(x, 2) for x in self.load_before],
            "load_after": [round(x, 2) for x in os.getloadavg()],
            "started_utc": self.started_utc.isoformat(timespec="seconds"),
            "duration_s": round(time.monotonic() - self.started, 1),
            "git_commit": _git_commit(),
            "figures": dict(figures),
            "series": {k: {n: list(v) for n, v in g.items()} for k, g in (series or {}).items()},
            "notes": notes,
        }
        path = RESULTS_DIR / f"{self.name}.json"
        path.write_text(json.dumps(record, indent=2, allow_nan=False) + "\n")
        print(f"result written to {path.relative_to(REPOSITORY)}", file=sys.stderr)
        return path
