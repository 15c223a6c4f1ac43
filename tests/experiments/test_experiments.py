"""The paper's experiments through the daemon's loop (the fast subset; README has the full run)."""

import math
from pathlib import Path

import numpy as np
import pytest

from labd.cli import main
from labd.experiments import experiments_dir, load_experiment, reproduce_experiments, run_experiment
from labd.model import Chain, Disturbance, attainable_equilibrium, mass_matrix
from labd.rig import SimRig

FIG10_11 = ["fig10_compact_alpha20", "fig10_pid_ki10", "fig10_pid_ki20",
            "fig11_compact_alpha10", "fig11_pid_ki10"]


def test_figs_10_and_11_agree_with_the_paper(tmp_path: Path) -> None:
    rows = reproduce_experiments(only=FIG10_11, out_dir=tmp_path, workers=2)
    assert {r.experiment for r in rows} == set(FIG10_11)
    assert all(r.ok for r in rows), [r for r in rows if not r.ok]
    by_key = {(r.experiment, r.quantity.split()[0]): r for r in rows}
    # The PID with Ki = 10 under 3 g overshoots (29) by points, not by noise.
    assert by_key[("fig10_pid_ki10", "overshoot_pct")].labd >= 3.0
    # Ki = 20: larger overshoot again; the paper's "unstable" stays a documented disagreement.
    assert by_key[("fig10_pid_ki20", "overshoot_pct")].labd >= 1.5
    assert by_key[("fig10_pid_ki20", "late_swing_rad")].verdict == "known"
    # (29) after the mass: u rises by what xi rises.
    assert by_key[("fig11_compact_alpha10", "input_rise_over_estimate_rise")].labd == (
        pytest.approx(1.0, abs=0.1))
    assert (tmp_path / "fig_10.png").stat().st_size > 10_000
    assert (tmp_path / "runs" / "fig11_pid_ki10.csv").is_file()


def test_every_shipped_experiment_file_is_valid() -> None:
    paths = sorted(experiments_dir().glob("*.toml"))
    assert len(paths) >= 20
    for path in paths:
        load_experiment(path)


SHORT = """title = "short"
figure = "Test"
profile = "sim"
[mounting]
gravity = "against_bending"
[controller]
kind = "compact"
kv = 1.0
kp = 0.025
km = 20.0
alpha = 10.0
n = 3
[protocol]
setpoints_rad = [0.5]
step_s = 3.0
late_window_s = 1.0
[[paper]]
quantity = "final_error_pct"
says = "reaches theta_d"
at_most = 2.0
"""


def test_a_known_disagreement_that_agrees_is_stale_and_fails(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    (tmp_path / "short.toml").write_text(SHORT + 'known_disagreement = "it does not"\n')
    code = main(["reproduce", "--experiments", "--scenarios", str(tmp_path), "--workers", "1",
                 "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert code == 1
    assert "STALE" in out and "the note is stale" in out


def test_a_bad_experiment_file_is_refused_with_its_key(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "bad.toml").write_text(SHORT.replace("kp = 0.025", "kp = 0.025\nKi = 3.0"))
    code = main(["reproduce", "--experiments", "--scenarios", str(tmp_path)])
    assert code == 2
    assert "bad.toml: controller: the compact law has no Ki" in capsys.readouterr().err


def test_the_tip_mass_weighs_and_adds_inertia() -> None:
    chain = Chain.paper(3, length=0.03, mass=0.0015, stiffness=0.004, damping=3e-5)
    loaded = chain.with_tip_mass(0.003)
    q = np.array([0.1, 0.2, 0.1])
    # Inertia: the tip mass at the end of every link, a[tip, i] = l_i.
    extra = mass_matrix(loaded, q) - mass_matrix(chain, q)
    assert np.all(np.linalg.eigvalsh(extra) >= -1e-15) and extra[0, 0] > 0
    # Weight: vented, the rig sags to the attainable equilibrium (21) of links plus mass.
    rig = SimRig(chain, moment_per_bar_n_m=1.2e-3, regulator_lag_s=0.01)
    gravity = Disturbance("gravity", 9.81, 0.0, "up")
    rig.set_disturbance(gravity)
    rig.set_tip_mass(0.003)
    for i in range(1, 121):
        rig.advance(0.025 * i)
    sag = rig.plant.theta
    expected = attainable_equilibrium(loaded, sag, gravity.d0, gravity)
    assert sag < -0.2  # 3 g at 26 mm on k = 4 N mm/rad joints
    assert np.allclose(rig.plant.q, expected.q, atol=1e-4) and abs(expected.u) < 1e-6
    with pytest.raises(ValueError, match="tip mass"):
        rig.set_tip_mass(math.nan)


def test_the_experiment_runs_through_the_state_machine() -> None:
    experiment = load_experiment(experiments_dir() / "fig11_compact_alpha10.toml")
    result = run_experiment(experiment, "fig11_compact_alpha10")
    step = result.steps[0]
    # Vented until armed: the step starts from the rest pose, sagging under the links' weight,
    # with the bumpless law's first small input; the mass goes on once theta_d is reached.
    assert step.theta_true[0] < 0 and 0 < step.u[0] < 0.5e-3
    assert step.attached_s is not None and step.attached_s > 0
    reached = step.t[np.nonzero(step.theta >= step.theta_d)[0][0]]
    assert step.attached_s == pytest.approx(reached)
    assert step.t.size == round(experiment.protocol.step_s / 0.025)


def test_u_tilde_zero_holds_xi_at_zero_and_leaves_a_large_error() -> None:
    # The paper's "u~ = 0": the compensation removed. A zero start with alpha = 0 holds xi at
    # 0; the daemon's bumpless start would hold it at the rest pose's weight instead.
    experiment = load_experiment(experiments_dir() / "fig9_no_compensation.toml")
    assert experiment.controller.settings() == {"estimate_start": "zero"}
    short = experiment.model_copy(update={"protocol": experiment.protocol.model_copy(
        update={"step_s": 6.0, "late_window_s": 1.0})})
    result = run_experiment(short, "fig9_no_compensation")
    step = result.steps[0]
    assert np.all(step.estimate == 0.0)
    assert result.summary["final_error_pct"] > 20.0
    bumpless = short.model_copy(update={"controller": short.controller.model_copy(
        update={"estimate_start": None})})
    assert run_experiment(bumpless, "bumpless").summary["final_error_pct"] < 5.0


def test_estimate_start_is_a_setting_of_law_29_only(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    pid = SHORT.replace('kind = "compact"\nkv = 1.0\nkp = 0.025\nkm = 20.0\nalpha = 10.0\nn = 3',
                        'kind = "pid"\nKp = 0.5\nKv = 0.05\nKi = 5.0\nestimate_start = "zero"')
    (tmp_path / "pid.toml").write_text(pid)
    assert main(["reproduce", "--experiments", "--scenarios", str(tmp_path)]) == 2
    assert "controller: the pid law has no estimate_start" in capsys.readouterr().err
    (tmp_path / "pid.toml").write_text(SHORT.replace("n = 3", 'n = 3\nestimate_start = "warm"'))
    assert main(["reproduce", "--experiments", "--scenarios", str(tmp_path)]) == 2
    assert "controller.estimate_start" in capsys.readouterr().err
