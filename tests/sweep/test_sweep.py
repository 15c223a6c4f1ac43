"""`labd sweep` as a user runs it: locally, on a Dask cluster, interrupted and resumed."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from labd.cli import main
from labd.scenarios import load_scenario, paper_scenarios_dir, run_scenario
from labd.sweep import SweepSpec, integrate_pid_batch, paper_verdict, parse_set

FIG2_PID = paper_scenarios_dir() / "fig2b_pid_ki10.toml"
FIG2_ES = paper_scenarios_dir() / "fig2a_es_alpha10.toml"
FIG4_PID_GRAVITY = paper_scenarios_dir() / "fig4b_pid_gravity_down.toml"


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


# --- what can be swept, and what is refused ------------------------------------------------


def test_values_ranges_and_bare_words_parse() -> None:
    assert parse_set("controller.alpha=1,5,10").values == (1, 5, 10)
    assert parse_set("disturbance.value=-0.2:0:3").values == (-0.2, -0.1, 0.0)
    assert parse_set("plant.n=3:9:4").values == (3, 5, 7, 9)
    assert parse_set("disturbance.kind=tip_force,'gravity'").values == ("tip_force", "gravity")
    assert parse_set("controller.u_min=-inf,0").values == (-math.inf, 0)
    ranged = parse_set("controller.Ki=5:20")
    assert ranged.is_range and (ranged.low, ranged.high) == (5.0, 20.0)


@pytest.mark.parametrize(
    ("option", "key", "problem"),
    [
        ("controller.alhpa=1,2", "controller.alhpa", "unknown key"),
        ("plant.stiffness=5,-1", "plant.stiffness", "greater than 0"),
        ("disturbance.kind=magnet", "disturbance.kind", "tip_moment"),
        ("title.x=1", "title.x", "is a value, not a table"),
        ("controller.Ki=5:20", "controller.Ki", "--random"),
    ],
)
def test_bad_keys_and_values_are_refused_naming_the_key(tmp_path, capsys, option, key,
                                                        problem) -> None:
    out = tmp_path / "out"
    assert main(["sweep", str(FIG2_PID), "--set", option, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert key in err and problem in err
    assert not out.exists()


def test_any_dotted_key_reaches_the_scenario() -> None:
    spec = SweepSpec(FIG2_PID, [parse_set("plant.stiffness=4,6"), parse_set("duration_s=2"),
                                parse_set("disturbance.onset_s=0.5")])
    variants = spec.variants()
    assert [v.scenario.plant.stiffness for v in variants] == [4.0, 6.0]
    assert all(v.scenario.duration_s == 2.0 for v in variants)
    assert all(v.scenario.disturbance.onset_s == 0.5 for v in variants)
    assert variants[0].scenario.controller.Ki == 10  # the rest comes from the base file


def test_the_paper_verdict_follows_the_stability_calculator() -> None:
    base = load_scenario(FIG2_ES)
    low = base.model_copy(update={"controller": base.controller.model_copy(
        update={"alpha": 0.2})})
    assert paper_verdict(base) == (True, "holds")
    holds, words = paper_verdict(low)  # Prop. 2 needs alpha > (1 + 4)/16
    assert holds is False and "Proposition 2" in words
    assert paper_verdict(load_scenario(FIG2_PID))[0] is None


# --- the batched integrator against the per-variant reference ------------------------------


def test_batched_pid_matches_the_per_variant_reference() -> None:
    """Each variant agrees with its own Radau run (rtol 1e-6): theta to 5e-5 rad, u to 1e-2."""
    base = load_scenario(FIG2_PID).model_copy(update={"duration_s": 2.0})
    changes = [
        {"controller": {"Ki": 10.0}},
        {"controller": {"Ki": 20.0, "Kv": 0.05}},
        {"controller": {"Ki": 5.0, "u_min": 0.0}},  # saturates: anti-windup engaged
        {"disturbance": {"onset_s": 0.75, "value": -2.0}},  # a load attached mid-run
        {"disturbance": {"onset_s": 1.2345, "value": -2.0}},  # between two samples
    ]
    variants = []
    for change in changes:
        update = {name: getattr(base, name).model_copy(update=values)
                  for name, values in change.items()}
        variants.append(base.model_copy(update=update))
    outcomes = integrate_pid_batch(variants)
    for scenario, outcome in zip(variants, outcomes, strict=True):
        reference = run_scenario(scenario.model_copy(update={"solver": "radau"}))
        trajectory = outcome.trajectory
        assert trajectory is not None
        ref = reference.trajectory
        # The same samples as the reference, the one at an onset between two included.
        assert trajectory.t.size == ref.t.size
        assert np.max(np.abs(trajectory.t - ref.t)) < 1e-12
        assert np.max(np.abs(trajectory.theta - ref.theta)) < 5e-5
        assert np.max(np.abs(trajectory.u - ref.u)) < 1e-2
        theta_d = scenario.setpoint.theta
        peak = (trajectory.theta.max() - theta_d) / theta_d * 100
        assert abs(max(peak, 0) - reference.summary["overshoot_pct"]) < 0.01


@pytest.mark.parametrize(("base", "change", "u_tolerance"), [
    # The chain's weight (x10), hanging down. Its first samples come from a cubic over steps
    # that grew from 1e-4 s, through points bunched near t = 0: theta_dot is 0.6 % (0.08
    # rad/s) off at t = 0.02 s, and with it u (Kv = 0.2); theta and q are not.
    (FIG4_PID_GRAVITY, {}, 2e-2),
    (FIG2_PID, {"disturbance": {"kind": "tip_force", "value": -5.0, "onset_s": 0.5}}, 1e-2),
    (FIG2_PID, {"plant": {"n": 6}}, 1e-2),  # another model size: 13 states
])
def test_batched_pid_matches_the_reference_for_every_disturbance_and_size(
        base, change, u_tolerance) -> None:
    """The compiled integrator's other branches: gravity and tip-force loads, n = 6."""
    scenario = load_scenario(base).model_copy(update={"duration_s": 2.0})
    update = {name: getattr(scenario, name).model_copy(update=values)
              for name, values in change.items()}
    scenario = scenario.model_copy(update=update)
    (outcome,) = integrate_pid_batch([scenario])
    reference = run_scenario(scenario.model_copy(update={"solver": "radau"})).trajectory
    assert outcome.trajectory is not None
    assert outcome.trajectory.t.size == reference.t.size
    assert np.max(np.abs(outcome.trajectory.theta - reference.theta)) < 5e-5
    assert np.max(np.abs(outcome.trajectory.q - reference.q)) < 5e-5
    assert np.max(np.abs(outcome.trajectory.u - reference.u)) < u_tolerance


def test_a_runaway_variant_is_marked_diverged_and_the_sweep_still_succeeds(tmp_path) -> None:
    out = tmp_path / "out"
    assert main(["sweep", str(FIG2_PID), "--set", "controller.Kp=0.2,-60",
                 "--set", "duration_s=1", "--workers", "1", "--out", str(out)]) == 0
    rows = read_csv(out / "results.csv")
    assert [r["status"] for r in rows] == ["ok", "diverged"]
    assert "ran away" in rows[1]["message"] and 0 < float(rows[1]["diverged_at_s"]) < 1
    assert rows[1]["overshoot_pct"] == ""


def test_a_scenario_run_that_diverged_or_whose_solver_gave_up_says_why(tmp_path,
                                                                        monkeypatch) -> None:
    # Through labd simulate's own path (--engine scenario): the reason in summary.json
    # (diverged_reason, solver_failure) reaches the row's message.
    out = tmp_path / "out"
    assert main(["sweep", str(FIG2_PID), "--set", "controller.Kp=0.2,-60", "--engine",
                 "scenario", "--set", "duration_s=1", "--workers", "1",
                 "--out", str(out)]) == 0
    rows = read_csv(out / "results.csv")
    assert [r["status"] for r in rows] == ["ok", "diverged"]
    assert "2 pi" in rows[1]["message"] or "beyond" in rows[1]["message"], rows[1]["message"]
    import labd.scenarios._closed_loop as closed_loop
    monkeypatch.setattr(closed_loop, "RODAS3_MAX_STEPS", 10)  # the default solver gives up
    monkeypatch.setattr(closed_loop, "RADAU_FALLBACK_EVALUATIONS", 10)  # and its fallback
    out = tmp_path / "failed"
    assert main(["sweep", str(FIG2_PID), "--set", "controller.Kp=0.2", "--engine", "scenario",
                 "--set", "duration_s=1", "--workers", "1", "--out", str(out)]) == 1
    (row,) = read_csv(out / "results.csv")
    assert row["status"] == "solver_failed" and row["message"], row


# --- local runs, resume, Ctrl-C -----------------------------------------------------------


def test_a_local_grid_writes_csv_parquet_and_map(tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    code = main(["sweep", str(FIG2_PID), "--set", "controller.Ki=5,10,20",
                 "--set", "controller.Kv=0.1,0.2", "--set", "duration_s=2",
                 "--workers", "2", "--out", str(out)])
    assert code == 0
    err = capsys.readouterr().err
    assert "ETA" in err and "6/6" in err and "6 of 6 variants ran" in err
    rows = read_csv(out / "results.csv")
    assert len(rows) == 6
    assert {"controller.Ki", "controller.Kv", "duration_s", "status", "overshoot_pct",
            "settling_time_s", "wall_s", "worker"} <= set(rows[0])
    assert {r["worker"] for r in rows} == {"local"}
    assert [(r["controller.Ki"], r["controller.Kv"]) for r in rows] == [
        ("5", "0.1"), ("5", "0.2"), ("10", "0.1"), ("10", "0.2"), ("20", "0.1"), ("20", "0.2")]
    # More integral gain, more overshoot (Fig. 2b: 8.7 % at Ki = 10, 22.5 % at 20).
    overshoot = {(r["controller.Ki"], r["controller.Kv"]): float(r["overshoot_pct"])
                 for r in rows}
    assert overshoot[("5", "0.2")] < overshoot[("10", "0.2")] < overshoot[("20", "0.2")]
    assert abs(overshoot[("10", "0.2")] - 8.79) < 0.05
    table = pq.read_table(out / "results.parquet").to_pylist()
    assert [t["overshoot_pct"] for t in table] == pytest.approx(
        [float(r["overshoot_pct"]) for r in rows])
    assert (out / "map.png").stat().st_size > 10_000


def test_resume_skips_what_finished_and_refuses_another_sweep(tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    args = ["sweep", str(FIG2_PID), "--set", "controller.Ki=5,10", "--set", "duration_s=1",
            "--workers", "1", "--out", str(out)]
    assert main(args) == 0
    journal = (out / "rows.jsonl").read_text()
    capsys.readouterr()
    assert main(args) == 2  # the folder holds a sweep: not silently overwritten
    assert "--resume" in capsys.readouterr().err
    assert main([*args, "--resume"]) == 0
    assert (out / "rows.jsonl").read_text() == journal  # nothing ran again
    other = ["sweep", str(FIG2_PID), "--set", "controller.Ki=5,30", "--set", "duration_s=1",
             "--out", str(out), "--resume"]
    assert main(other) == 2
    assert "different sweep" in capsys.readouterr().err


def _ctrl_c_as_at_a_terminal() -> None:
    # A shell without job control starts background commands with SIGINT ignored, and Python
    # then keeps it ignored: a suite run that way would send its Ctrl-C into the void.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_keeps_finished_rows_and_resume_finishes_the_rest(tmp_path) -> None:
    out = tmp_path / "sweep"
    alphas = [str(a) for a in range(5, 21)]
    command = [sys.executable, "-m", "labd", "sweep", str(FIG2_ES),
               "--set", f"controller.alpha={','.join(alphas)}",
               "--set", "duration_s=600", "--workers", "1", "--out", str(out)]
    # 600 s runs take about 0.25 s each in the compiled solver: the sweep is still inside one
    # when the signal lands (Python handles it only once the compiled call returns, the case
    # that used to come back as an error row). Sixteen of them: the signal sent after the
    # first row lands seconds before the last would end, even on a machine faster than ours.
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True,
                               preexec_fn=_ctrl_c_as_at_a_terminal)
    try:
        journal = out / "rows.jsonl"
        wait_for(lambda: journal.exists() and journal.read_text().count("\n") >= 1, 60,
                 "a first finished row")
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 130, err
    assert "interrupted" in err
    kept = read_csv(out / "results.csv")
    assert 1 <= len(kept) < len(alphas) and all(r["status"] == "ok" for r in kept)
    finished = subprocess.run([*command, "--resume"], capture_output=True, text=True,
                              timeout=120)
    assert finished.returncode == 0, finished.stderr
    rows = read_csv(out / "results.csv")
    assert [r["controller.alpha"] for r in rows] == alphas
    lines = (out / "rows.jsonl").read_text().splitlines()
    assert len(lines) == len(alphas)  # the kept rows were not run again


# --- Dask ---------------------------------------------------------------------------------


def test_on_a_local_dask_cluster_of_processes(tmp_path, capsys) -> None:
    from distributed import LocalCluster

    out = tmp_path / "sweep"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, host="127.0.0.1") as cluster:
        code = main(["sweep", str(FIG2_PID), "--set", "controller.Ki=5,10,20,40",
                     "--set", "duration_s=2", "--scheduler", cluster.scheduler_address,
                     "--out", str(out)])
        addresses = set(cluster.workers[name].worker_address for name in cluster.workers)
    assert code == 0, capsys.readouterr().err
    rows = read_csv(out / "results.csv")
    assert [r["status"] for r in rows] == ["ok"] * 4
    assert {r["worker"] for r in rows} <= addresses
    assert abs(float(rows[1]["overshoot_pct"]) - 8.79) < 0.05


def test_on_a_dask_scheduler_and_worker_started_with_the_dask_command(tmp_path) -> None:
    dask = str(Path(sys.executable).with_name("dask"))
    scheduler_file = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    scheduler = subprocess.Popen(
        [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
         "--scheduler-file", str(scheduler_file)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    worker = None
    try:
        wait_for(lambda: scheduler_file.exists() and scheduler_file.read_text().strip(), 60,
                 "the scheduler file")
        address = json.loads(scheduler_file.read_text())["address"]
        worker = subprocess.Popen(
            [dask, "worker", "--scheduler-file", str(scheduler_file), "--nworkers", "1",
             "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
            worker_addresses = set(client.scheduler_info()["workers"])
        out = tmp_path / "sweep"
        result = subprocess.run(
            [sys.executable, "-m", "labd", "sweep", str(FIG2_ES),
             "--set", "controller.alpha=0.2,10", "--set", "controller.kv=1,4",
             "--set", "duration_s=1", "--scheduler", address, "--out", str(out)],
            capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        rows = read_csv(out / "results.csv")
        assert len(rows) == 4 and {r["worker"] for r in rows} == worker_addresses
        verdicts = {(r["controller.alpha"], r["controller.kv"]): r["paper_conditions_hold"]
                    for r in rows}
        assert verdicts[("0.2", "1")] == "False" and verdicts[("10", "4")] == "True"
        assert (out / "map.png").exists()
    finally:
        for process in (worker, scheduler):
            if process is not None:
                process.terminate()
                try:
                    process.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    process.kill()
