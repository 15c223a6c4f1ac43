"""The paper's stability conditions, evaluated in its units (N mm) from labd's SI gains."""

import re

import pytest
from clocks import VirtualClock

from labd.control import (
    N_MM_PER_N_M,
    check_stability,
    corollary_1_window,
    proposition_2_bound,
    proposition_3_bound,
)
from labd.daemon.control import Daemon
from labd.profiles import load_profile
from labd.rig import build_rig
from labd.scenarios import load_scenario, paper_scenarios_dir

# The experiment's gains (Section 4.2, printed in N mm: kv = 1, kp = 0.01, D0 = 0.03) in SI.
PROTOTYPE = {"k": 4e-3, "D0": 3e-5, "n": 3, "kv": 1e-3, "kp": 1e-5, "km": 20, "mT": 0.0015}


def held(checks) -> dict[str, bool]:
    return {c.condition: c.holds for c in checks}


def test_corollary_1_gives_the_papers_interval_for_the_prototype() -> None:
    # The paper: 1 < alpha < 21 for D0 = 0.03 N mm s/rad, km = 20, k2 = 0.6, mT = 1.5 g.
    inside = check_stability("compact", **PROTOTYPE, alpha=10)
    assert inside[0].holds
    match = re.search(r"needs ([\d.]+) < alpha < ([\d.]+)", inside[0].explanation)
    assert match is not None
    low, high = float(match[1]), float(match[2])
    assert low == pytest.approx(1.0, abs=0.1) and high == pytest.approx(21.0, abs=0.7)
    assert "N mm" in inside[0].explanation
    assert not check_stability("compact", **PROTOTYPE, alpha=30)[0].holds


def test_compact_conditions_have_no_solution_with_too_little_damping() -> None:
    result = check_stability("compact", **{**PROTOTYPE, "D0": 1e-6}, alpha=10)
    assert not result[0].holds and "no real solutions" in result[0].explanation


def test_both_laws_are_judged_in_the_same_units() -> None:
    # Law (10)+(26) at the prototype's gains: in SI the 1 in (1 + kv)/(4 kv) would ask for
    # alpha > 250; in the paper's units (the ones of its 1 < alpha < 21) it asks for 0.5.
    kv_paper = PROTOTYPE["kv"] * N_MM_PER_N_M
    bound2 = proposition_2_bound(kv_paper)
    bound3 = proposition_3_bound(PROTOTYPE["D0"] * N_MM_PER_N_M, PROTOTYPE["km"])
    assert bound2 == pytest.approx(0.5) and bound3 < 1
    checks = check_stability("energy_shaping", **PROTOTYPE, alpha=10)
    assert all(c.holds for c in checks), [c.explanation for c in checks]
    assert f"= {bound2:.4g} 1/s" in checks[0].explanation
    # Below its bound (derived, not typed) each proposition fails, and says by how much.
    low = check_stability("energy_shaping", **PROTOTYPE, alpha=0.5 * bound3)
    assert held(low) == {"Proposition 2 (matched)": False, "Proposition 3 (unmatched)": False,
                         "(25) strict minimiser": True}
    # The same gains, law (29): its window is the Corollary's in the same units.
    window = corollary_1_window(PROTOTYPE["D0"] * N_MM_PER_N_M, PROTOTYPE["km"],
                                PROTOTYPE["mT"], 0.6)
    assert window is not None and window[0] < 10 < window[1]


def daemon_warnings(kind: str, gains: dict[str, float]) -> list[str]:
    profile = load_profile("sim")
    clock = VirtualClock()
    daemon = Daemon(profile, build_rig(profile, start_s=clock.now), clock=clock)
    return daemon.set_controller(kind, gains)


def test_law_10_26_warns_only_when_its_gains_break_the_conditions() -> None:
    # The sim profile is the prototype: the experiment's gains in SI, as a user would set them.
    gains = {"kv": 1e-3, "kp": 1e-5, "km": 20.0, "alpha": 10.0}
    assert not [w for w in daemon_warnings("energy_shaping", gains) if "Proposition" in w]
    # kv a thousand times too weak: Proposition 2 needs alpha > (1 + kv)/(4 kv) = 250.25.
    weak = daemon_warnings("energy_shaping", {**gains, "kv": 1e-6})
    assert any("Proposition 2" in w and "250.2" in w for w in weak), weak


def test_the_papers_fig_2_gains_hold_and_an_alpha_past_corollary_1_warns() -> None:
    scenario = load_scenario(paper_scenarios_dir() / "fig2a_es_alpha10.toml")
    c, plant = scenario.controller, scenario.plant
    gains = {"k": plant.stiffness, "D0": plant.damping, "n": plant.n, "kv": c.kv, "kp": c.kp,
             "km": c.km, "gamma": c.gamma, "mT": plant.mass}
    checks = check_stability("energy_shaping", **gains, alpha=c.alpha)
    assert all(ch.holds for ch in checks), [ch.explanation for ch in checks]
    # Only law (29)'s condition bounds alpha from above: on the prototype, past it warns.
    window = corollary_1_window(PROTOTYPE["D0"] * N_MM_PER_N_M, PROTOTYPE["km"],
                                PROTOTYPE["mT"], 0.6)
    assert window is not None
    excessive = daemon_warnings("compact", {"kv": 1e-3, "kp": 1e-5, "km": 20.0, "n": 3,
                                            "alpha": 2 * window[1]})
    assert any("Corollary 1" in w and f"< {window[1]:.4g} 1/s" in w for w in excessive), excessive
