"""scipy's solvers (``solver = "radau"``, ``"rk23"``) on a PID sliding along its input limit.

They integrate the PID's anti-windup in modes with located switches, as the default solver
does; before, Radau chattered across the switch on the README's sliding case and stopped
after 45 045 right-hand sides ("Required step size is less than spacing between numbers"),
reported as a divergence. A solver that gives up on a state still in range is reported as
such (``solver_failed``), not as a divergence.
"""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from test_solver_property import (
    DURATION_S,
    pid_case,
    readme_sliding_case,
    slid,
    sliding_scenarios,
)

from labd.cli import main
from labd.model import Disturbance, mass_matrix
from labd.scenarios import _closed_loop, paper_scenarios_dir, simulate
from labd.scenarios._pid_modes import Mode, PIDModes


def rms(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


@pytest.mark.parametrize("solver", ["radau", "rk23"])
def test_scipy_finishes_the_readme_sliding_case_and_agrees_with_the_default(solver) -> None:
    chain, disturbance, pid, reference = readme_sliding_case()
    default = simulate(chain, disturbance, pid, reference, DURATION_S)
    scipy = simulate(chain, disturbance, pid, reference, DURATION_S, solver=solver)
    assert scipy.status == "ok", scipy.stop_reason
    assert np.array_equal(scipy.t, default.t)
    assert rms(scipy.theta, default.theta) < 1e-5
    assert slid(scipy, pid.limits)  # it slides: u held at 0.6 while the integral moves
    assert np.all(scipy.u == 0.6)
    assert scipy.rhs_evaluations < 8_000  # Radau failed after 45 045 (3 239 now)


@settings(max_examples=1, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(sliding_scenarios())
@example(pid_case("ideal", 2, Disturbance("gravity", 71.41472561752788, onset_s=0.05,
                                          mounting="down"),
                  (0.6838072945545899, 0.044529115142814636, 16.79008850295809), (-0.2, 0.4),
                  -0.7073828798310331))  # slides along the lower limit
@example(pid_case("ideal", 4, Disturbance("tip_moment", -0.7610130281977927, onset_s=0.123),
                  (0.6737607927784504, 0.01, 17.80081941304563), (0.0, 0.6),
                  1.4161174685590794))  # slides along the upper limit, the onset mid-slide
@example(pid_case("prototype", 6, Disturbance("tip_force", -6.4e-264, onset_s=0.05),
                  (4e-05, 0.0001808576837209367, 0.014304491511749434), (0.0, 0.00048),
                  0.7662141849472017))  # drawn: reaches the limit where the integral freezes
def test_radau_agrees_with_the_default_on_pids_pressed_against_a_limit(case) -> None:
    # The last example was 0.24 rad off (u = v ran on past the limit) until a switching
    # function a hair below zero where a segment starts counted as zero: solve_ivp sees only
    # sign changes, so the mode's end went unseen.
    chain, disturbance, pid, reference = case
    default = simulate(chain, disturbance, pid, reference, DURATION_S)
    radau = simulate(chain, disturbance, pid, reference, DURATION_S, solver="radau")
    assert default.status == "ok", default.stop_reason
    assert radau.status == "ok", radau.stop_reason
    assert np.array_equal(radau.t, default.t)
    assert rms(radau.theta, default.theta) <= 1e-4
    assert slid(radau, pid.limits) == slid(default, pid.limits)


def test_the_sliding_rate_keeps_v_on_the_limit() -> None:
    # d/dt (Kp e - Kv thetadot) along the field with u at the limit, by central differences,
    # is what Ki zdot_eq must cancel for v = Kp e - Kv thetadot + Ki z to stay put.
    chain, disturbance, pid, reference = readme_sliding_case()
    modes = PIDModes(chain, disturbance, pid, reference, "Radau", 1e-6, 1e-9, lambda: None)
    n = chain.n
    rng = np.random.default_rng(12)
    for _ in range(5):
        q = rng.uniform(-0.6, 0.6, n)
        p = mass_matrix(chain, q) @ rng.uniform(-3, 3, n)
        y = np.concatenate([q, p, [0.01]])

        def v_without_integral(state):
            qdot = np.linalg.solve(mass_matrix(chain, state[:n]), state[n : 2 * n])
            return pid.Kp * (reference.theta_d - state[:n].sum()) - pid.Kv * qdot.sum()

        ydot = modes.field(y, Mode(1, "slides"), True).ydot
        h = 1e-6
        slope = (v_without_integral(y + h * ydot) - v_without_integral(y - h * ydot)) / (2 * h)
        assert pid.Ki * ydot[2 * n] == pytest.approx(-slope, rel=1e-6, abs=1e-9)


FIG2_PID = paper_scenarios_dir() / "fig2b_pid_ki10.toml"


def stalling_scenario(tmp_path: Path, monkeypatch) -> Path:
    """The Fig. 2 PID (0.5 s), with the default solver and its Radau hand-over starved."""
    text = FIG2_PID.read_text().replace("duration_s = 10.0", "duration_s = 0.5")
    path = tmp_path / "starved.toml"
    path.write_text(text)
    # Rodas3 stalls a quarter of the way in (at 0.13 s) and Radau runs out of right-hand
    # sides before the next sample: the solver gives up on a loop well inside its range.
    monkeypatch.setattr(_closed_loop, "RODAS3_MAX_STEPS", 400)
    monkeypatch.setattr(_closed_loop, "RADAU_FALLBACK_EVALUATIONS", 100)
    return path


def test_a_solver_that_gives_up_in_range_is_not_called_a_divergence(
    tmp_path, monkeypatch, capsys
) -> None:
    path = stalling_scenario(tmp_path, monkeypatch)
    out = tmp_path / "run"
    assert main(["simulate", str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err
    assert "the solver gave up at t =" in err and "not a divergence" in err
    assert "diverged" not in err and "more than 100 right-hand sides" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "solver_failed"
    assert "diverged_at_s" not in summary
    assert 0 < summary["solver_failed_at_s"] < 0.5
    assert "state still in range" in summary["solver_failure"]
    with (out / "trajectory.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert rows and float(rows[-1]["t"]) <= summary["solver_failed_at_s"]
    assert all(abs(float(r["theta"])) < 3.2 for r in rows)


def test_reproduce_counts_a_solver_failure_as_a_failure(tmp_path, monkeypatch, capsys) -> None:
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    stalling_scenario(scenarios, monkeypatch)
    # One worker process is forked from this one, so it sees the starved budgets too.
    assert main(["reproduce", "--scenarios", str(scenarios), "--workers", "1",
                 "--out", str(tmp_path / "out")]) == 1
    out = capsys.readouterr().out
    assert "starved: the solver gave up at t =" in out and "starved: diverged" not in out
    assert "0 of 2 reported quantities agree" in out
