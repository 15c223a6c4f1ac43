import re

import pytest

from labd.control import check_stability


def test_corollary_1_gives_the_papers_interval_for_the_prototype() -> None:
    # The paper: 1 < alpha < 21 for D0 = 0.03, km = 20, k2 = 0.6, mT = 1.5 g.
    inside = check_stability("compact", k=4.0, D0=0.03, n=3, kv=1, kp=0.01, km=20,
                             alpha=10, mT=0.0015)
    assert inside[0].holds
    match = re.search(r"needs ([\d.]+) < alpha < ([\d.]+)", inside[0].explanation)
    assert match is not None
    low, high = float(match[1]), float(match[2])
    assert low == pytest.approx(1.0, abs=0.1) and high == pytest.approx(21.0, abs=0.7)
    assert not check_stability("compact", k=4.0, D0=0.03, n=3, kv=1, kp=0.01, km=20,
                               alpha=30, mT=0.0015)[0].holds


def test_compact_conditions_have_no_solution_with_too_little_damping() -> None:
    result = check_stability("compact", k=4.0, D0=0.001, n=3, kv=1, km=20, alpha=10, mT=0.0015)
    assert not result[0].holds and "no real solutions" in result[0].explanation


def test_propositions_for_the_papers_simulation_gains() -> None:
    checks = {c.condition: c for c in check_stability(
        "energy_shaping", k=5.0, D0=0.01, n=3, kv=4, kp=0.01, km=20, alpha=10)}
    assert checks["Proposition 2 (matched)"].holds  # 10 > 5/16
    assert checks["Proposition 3 (unmatched)"].holds  # 10 > 1.2/0.8
    assert checks["(25) strict minimiser"].holds
    low = check_stability("energy_shaping", k=5.0, D0=0.01, n=3, kv=4, kp=0.01, km=20, alpha=1)
    assert not {c.condition: c for c in low}["Proposition 3 (unmatched)"].holds
    assert "1.5" in {c.condition: c for c in low}["Proposition 3 (unmatched)"].explanation
