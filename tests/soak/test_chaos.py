"""The chaos soak, short and seeded: faults of every kind at once, judged by the board's log.

benchmarks/chaos.py is the long version (``--minutes 60``); tests/support/chaos.py says what is
injected and how the judge works.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))

from chaos import Soak


@pytest.mark.parametrize("board", ["emulator", "firmware"])
def test_a_short_chaos_soak_breaks_no_invariant(tmp_path: Path, board: str) -> None:
    # The judge reads the board's own log: the Python emulator's, or the C firmware's host
    # build's own event lines.
    report = Soak(tmp_path, seconds=40.0, seed=1, readers=3, mean_gap_s=1.5, board=board).run()
    assert not report.violations, (
        f"{len(report.violations)} violations "
        f"(replay: benchmarks/chaos.py --seed 1 --board {board}):\n"
        + report.describe_violations())
    # The soak did what it says: many faults of many kinds, pressurised in between.
    assert sum(report.injected.values()) >= 10 and len(report.injected) >= 6, report.injected
    assert report.arms >= 5 and report.pressurised_s > 5.0, report.summary()
    assert report.estop_latencies_s and report.estops_unanswered == 0, report.summary()
    # Runs whose folder the soak deleted are not judged: at least one other must have been.
    assert report.runs_checked >= 1 and report.telemetry_messages > 1000, report.summary()
    # Both processes' memory is in the figures the benchmark writes.
    figures = report.summary()
    assert figures["control_rss_max_mb"] > 0 and figures["api_rss_max_mb"] > 0, figures
