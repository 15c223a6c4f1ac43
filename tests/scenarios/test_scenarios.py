"""Scenario files, `labd simulate` and `labd reproduce` as a user runs them."""

import csv
import itertools
import json
from pathlib import Path

import pytest

from labd.cli import main
from labd.core import ScenarioError
from labd.scenarios import format_table, load_scenario, paper_scenarios_dir, reproduce

FIG2_PID = paper_scenarios_dir() / "fig2b_pid_ki10.toml"


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def good_text() -> str:
    return FIG2_PID.read_text().replace("duration_s = 10.0", "duration_s = 1.0")


@pytest.mark.parametrize(
    ("change", "key", "problem"),
    [
        (("\nKi = 10", "\nKi = 10\nKd = 3"), "controller.Kd", "unknown key"),
        (("stiffness = 5.0", "stiffness = -5.0"), "plant.stiffness", "greater than 0"),
        (("Ki = 10\n", ""), "controller", "needs Ki"),
        (('kind = "tip_moment"', 'kind = "magnet"'), "disturbance.kind", "tip_moment"),
        (("duration_s = 1.0", 'duration_s = "long"'), "duration_s", "number"),
        (("stiffness = 5.0", "stiffness = nan"), "plant.stiffness", "finite"),
    ],
)
def test_bad_scenarios_name_file_and_key(tmp_path, change, key, problem) -> None:
    path = write(tmp_path, good_text().replace(*change, 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.key == key
    assert str(path) in str(info.value) and problem in str(info.value)


def test_simulate_refuses_a_bad_file_and_writes_nothing(tmp_path, capsys) -> None:
    path = write(tmp_path, good_text().replace("mass = 1.5", "mass = 1.5\ncolour = 'red'"))
    out = tmp_path / "out"
    assert main(["simulate", str(path), "--out", str(out)]) == 2
    assert "plant.colour: unknown key" in capsys.readouterr().err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [path]


def test_simulate_writes_trajectory_summary_and_panels(tmp_path, capsys) -> None:
    path = write(tmp_path, good_text())
    out = tmp_path / "run"
    assert main(["simulate", str(path), "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    with (out / "trajectory.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert {"t", "theta", "theta_dot", "u", "estimate", "q1", "q2", "q3"} <= set(rows[0])
    times = [float(r["t"]) for r in rows]
    assert times[-1] == pytest.approx(1.0)
    assert max(b - a for a, b in itertools.pairwise(times)) <= 0.025
    summary = json.loads((out / "summary.json").read_text())
    for key in ("overshoot_pct", "settling_time_s", "final_theta_rad", "estimate_final",
                "solver_wall_s"):
        assert key in summary
    assert summary["final_theta_rad"] == pytest.approx(float(rows[-1]["theta"]))
    assert printed["final_theta_rad"] == summary["final_theta_rad"]
    assert (out / "panels.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_reproduce_matches_every_number_the_paper_reports(tmp_path) -> None:
    rows = reproduce(out_dir=tmp_path)
    failing = [r for r in rows if not r.agrees]
    assert not failing, format_table(failing)
    reported = {(r.scenario, r.quantity): r.labd for r in rows}
    assert reported[("fig2b_pid_ki10", "overshoot_pct")] == pytest.approx(8.7, abs=0.5)
    assert reported[("fig3b_pid_ki20", "overshoot_pct")] == pytest.approx(25.4, abs=0.5)
    assert reported[("fig3a_es_alpha20", "estimate_final")] == pytest.approx(-10, rel=0.02)
    shipped = {p.stem for p in paper_scenarios_dir().glob("*.toml")}
    assert {p.name for p in tmp_path.iterdir()} == shipped


def test_reproduce_reports_a_disagreement(tmp_path, capsys) -> None:
    text = FIG2_PID.read_text().replace("value = 8.7", "value = 30.0").replace(
        'says = "8.7 %"', 'says = "30 %"')
    (tmp_path / "wrong.toml").write_text(text)
    assert main(["reproduce", "--scenarios", str(tmp_path), "--workers", "1",
                 "--out", str(tmp_path / "out")]) == 1
    assert "NO" in capsys.readouterr().out


def test_reproduce_writes_its_figures_to_a_folder_it_names(tmp_path, monkeypatch,
                                                           capsys) -> None:
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    (scenarios / "short.toml").write_text(good_text())
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    main(["reproduce", "--scenarios", str(scenarios), "--workers", "1"])
    out = capsys.readouterr().out
    folder = here / "labd-reproduce"
    assert (folder / "short" / "panels.png").is_file()
    assert f"figures and data in {folder}" in out
    assert "README" not in out and "docs/how-to/reproduce.md" in out
