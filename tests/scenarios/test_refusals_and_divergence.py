"""Scenario files that would be misread are refused; runs that leave the physical range stop."""

import csv
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from labd.cli import main
from labd.core import ScenarioError
from labd.scenarios import load_scenario, paper_scenarios_dir, run_scenario

FIG2_PID = paper_scenarios_dir() / "fig2b_pid_ki10.toml"


def scenario_text(duration: float = 1.0) -> str:
    return FIG2_PID.read_text().replace("duration_s = 10.0", f"duration_s = {duration}")


def write(tmp_path: Path, text: str, name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("change", "key", "problem"),
    [
        (("Ki = 10\n", "Ki = 10\nalpha = 20\n"), "controller.alpha", "the pid law has no alpha"),
        (("Ki = 10\n", "Ki = 10\nD0 = 0.02\n"), "controller.D0", "belongs to compact"),
        (("onset_s = 0.0", "onset_s = 2.5"), "disturbance.onset_s", "not before the end"),
        (('quantity = "overshoot_pct"', 'quantity = "overshot_pct"'), "paper.0.quantity",
         "unknown quantity 'overshot_pct'"),
    ],
)
def test_misreadable_files_are_refused_with_file_and_key(tmp_path, change, key, problem) -> None:
    path = write(tmp_path, scenario_text().replace(*change, 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.key == key
    assert str(path) in str(info.value) and problem in str(info.value)


def test_gains_of_the_law_itself_are_accepted(tmp_path) -> None:
    text = (scenario_text().replace('kind = "pid"', 'kind = "compact"')
            .replace("Kp = 0.2\nKv = 0.2\nKi = 10\n",
                     "kv = 0.2\nkp = 1\nkm = 0.2\nalpha = 10\nn = 3\nD0 = 0.02\ngamma = 0.1\n"))
    assert load_scenario(write(tmp_path, text)).controller.D0 == 0.02


def test_the_onset_sample_is_kept(tmp_path) -> None:
    text = scenario_text(0.5).replace("onset_s = 0.0", "onset_s = 0.3")
    result = run_scenario(load_scenario(write(tmp_path, text)))
    times = list(result.trajectory.t)
    assert any(math.isclose(t, 0.3) for t in times)
    assert max(b - a for a, b in itertools.pairwise(times)) <= 0.01 + 1e-12


def test_out_naming_a_file_is_refused_and_the_file_is_left_alone(tmp_path, capsys) -> None:
    path = write(tmp_path, scenario_text(0.2))
    target = tmp_path / "results.txt"
    target.write_text("keep me")
    assert main(["simulate", str(path), "--out", str(target)]) == 2
    assert "is a file" in capsys.readouterr().err
    assert target.read_text() == "keep me"


@pytest.mark.parametrize(
    "change",
    [("Kp = 0.2", "Kp = -50"), ("theta = 1.5707963267948966", "theta = 100.0")],
    ids=["negative-gain", "setpoint-100-rad"],
)
def test_a_diverging_run_stops_writes_what_it_has_and_exits_non_zero(
    tmp_path, capsys, change
) -> None:
    path = write(tmp_path, scenario_text(3.0).replace(*change, 1))
    out = tmp_path / "run"
    assert main(["simulate", str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "diverged at t =" in err and str(path) in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "diverged"
    assert 0 < summary["diverged_at_s"] < 3.0
    with (out / "trajectory.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert rows and float(rows[-1]["t"]) <= summary["diverged_at_s"]
    assert all(math.isfinite(float(r["theta"])) for r in rows)


def test_reproduce_counts_a_diverged_run_as_a_failure(tmp_path, capsys) -> None:
    text = scenario_text(2.0).replace("Kp = 0.2", "Kp = -50")
    write(tmp_path, text, "unstable.toml")
    assert main(["reproduce", "--scenarios", str(tmp_path), "--workers", "1",
                 "--out", str(tmp_path / "out")]) == 1
    out = capsys.readouterr().out
    assert "unstable: diverged at t =" in out
    assert "0 of 2 reported quantities agree" in out


def test_the_fig2_pid_at_the_default_limit_stays_finite_and_agrees_with_radau(tmp_path) -> None:
    # With u >= 0 the fixed-step ROS2 blew up to NaN here and reported success.
    text = scenario_text(1.0).replace("u_min = -inf", "u_min = 0.0")
    scenario = load_scenario(write(tmp_path, text))
    fast = run_scenario(scenario)
    tight = run_scenario(scenario.model_copy(update={"solver": "radau", "rtol": 1e-8,
                                                     "atol": 1e-11}))
    assert fast.summary["status"] == "ok"
    assert fast.trajectory.u.min() == 0.0  # the limit is reached
    assert fast.summary["overshoot_pct"] == pytest.approx(tight.summary["overshoot_pct"],
                                                          abs=1e-3)
    assert float(np.max(np.abs(fast.trajectory.theta - tight.trajectory.theta))) < 1e-4


def test_a_run_the_default_solver_cannot_finish_is_finished_by_radau(tmp_path, monkeypatch) -> None:
    from labd.scenarios import _closed_loop

    scenario = load_scenario(write(tmp_path, scenario_text(0.5)))
    whole = run_scenario(scenario)
    # About 12 right-hand sides a step: this stalls it half way through the run.
    monkeypatch.setattr(_closed_loop, "RODAS3_MAX_STEPS", whole.summary["rhs_evaluations"] // 24)
    finished = run_scenario(scenario)
    assert finished.summary["status"] == "ok"
    assert np.array_equal(finished.trajectory.t, whole.trajectory.t)
    assert float(np.max(np.abs(finished.trajectory.theta - whole.trajectory.theta))) < 1e-4
    assert set(finished.trajectory.terms) == set(whole.trajectory.terms)
    assert finished.summary["rhs_evaluations"] != whole.summary["rhs_evaluations"]  # Radau ran
