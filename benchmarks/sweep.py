"""Throughput of `labd sweep`: 1000 Fig. 2 PID variants against 1000 plain-scipy LSODA runs.

Run by hand:  .venv/bin/python benchmarks/sweep.py [--variants 1000] [--lsoda 1000]
                  [--workers 1,2] [--dask]
Both sides integrate the same closed-loop equations (plant (2) with the PID and its
integral state, as labd's offline simulator writes them) for 10 s from rest, sampled every
10 ms. LSODA runs one variant at a time through `solve_ivp` with labd's scipy tolerances
(rtol 1e-6, atol 1e-9); the sweep goes through `run_sweep` (validation of every variant,
chunks, the journal, results.csv and results.parquet included). Accuracy of both against a
tight Radau run (rtol 1e-10) of a few variants is printed alongside. With --lsoda below the
variant count, the LSODA wall is scaled to the variant count (runs are independent).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from _lsoda import pid_theta_lsoda
from _results import Result

from labd.scenarios import Scenario, paper_scenarios_dir, run_scenario, simulate
from labd.sweep import SweepSpec, integrate_pid_batch, parse_set, run_sweep

BASE = paper_scenarios_dir() / "fig2b_pid_ki10.toml"


def lsoda_run(scenario: Scenario) -> np.ndarray:
    """theta on the 10 ms grid, by solve_ivp(LSODA) on the plain closed-loop equations."""
    return pid_theta_lsoda(scenario)[0]


def overshoot(theta: np.ndarray, theta_d: float) -> float:
    return max(0.0, (float(theta.max()) - theta_d) / theta_d * 100)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variants", type=int, default=1000)
    parser.add_argument("--lsoda", type=int, default=1000, help="LSODA runs actually made")
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--dask", action="store_true", help="also on a 2-process LocalCluster")
    parser.add_argument("--accuracy", type=int, default=3, help="variants checked against Radau")
    args = parser.parse_args()
    record = Result("sweep")
    figures: dict[str, float | int] = {"variants": args.variants, "lsoda_runs": args.lsoda}
    spec = SweepSpec(BASE, [parse_set("controller.Ki=5:20"), parse_set("controller.Kv=0.1:0.4")],
                     random=args.variants, seed=1)
    started = time.perf_counter()
    variants = spec.variants()
    validation = time.perf_counter() - started
    print(f"{args.variants} variants of {BASE.name} (Ki in [5, 20], Kv in [0.1, 0.4]), 10 s each;"
          f" validating them all: {validation:.2f} s")

    # Accuracy: both against Radau at rtol 1e-10 on three variants.
    print(f"accuracy against Radau (rtol 1e-10), {args.accuracy} variant(s):")
    checked = variants[: args.accuracy]
    batched = integrate_pid_batch([v.scenario for v in checked])
    for v, outcome in zip(checked, batched, strict=True):
        s = v.scenario
        chain, disturbance = s.plant.chain(), s.disturbance.disturbance()
        tight = simulate(chain, disturbance, s.controller.build(chain, disturbance),
                         s.reference(), s.duration_s, solver="radau", rtol=1e-10, atol=1e-13)
        assert outcome.trajectory is not None
        theta_d = s.setpoint.theta
        lsoda = lsoda_run(s)
        print(f"  Ki {s.controller.Ki:6.3f} Kv {s.controller.Kv:5.3f}: overshoot radau "
              f"{overshoot(tight.theta, theta_d):.4f} %, lsoda {overshoot(lsoda, theta_d):.4f} %,"
              f" batched {overshoot(outcome.trajectory.theta, theta_d):.4f} %; max |theta error|"
              f" lsoda {np.max(np.abs(lsoda - tight.theta)):.1e} rad, batched "
              f"{np.max(np.abs(outcome.trajectory.theta - tight.theta)):.1e} rad")

    # The reference: one LSODA run after another.
    runs = min(args.lsoda, args.variants)
    walls = []
    started = time.perf_counter()
    for v in variants[:runs]:
        begun = time.perf_counter()
        lsoda_run(v.scenario)
        walls.append(time.perf_counter() - begun)
    lsoda_total = (time.perf_counter() - started) * args.variants / runs
    print(f"LSODA sequential: {runs} runs, median {statistics.median(walls) * 1e3:.1f} ms per run,"
          f" {lsoda_total:.1f} s for {args.variants}"
          + ("" if runs == args.variants else f" (scaled from {runs})"))
    figures |= {"validation_s": validation, "lsoda_median_per_run_ms":
                statistics.median(walls) * 1e3, "lsoda_total_s": lsoda_total}
    first = variants[0].scenario
    print(f"  {first.solver} (labd simulate's solver) for comparison: "
          f"{run_scenario(first).summary['solver_wall_s']:.3f} s per run")

    for workers in [int(w) for w in args.workers.split(",")]:
        with tempfile.TemporaryDirectory() as out:
            begun = time.perf_counter()
            report = run_sweep(spec, Path(out) / "sweep", workers=workers,
                               progress=open("/dev/null", "w"))  # noqa: SIM115
            wall = time.perf_counter() - begun
        ok = sum(1 for r in report.rows if r["status"] == "ok")
        print(f"labd sweep, {workers} local worker(s): {wall:.2f} s for {report.total} "
              f"({ok} ok), {report.total / wall:.0f} variants/s, ratio to LSODA "
              f"{wall / lsoda_total:.4f}")
        figures |= {f"sweep_{workers}_workers_s": wall,
                    f"sweep_{workers}_workers_variants_per_s": report.total / wall,
                    f"sweep_{workers}_workers_to_lsoda_ratio": wall / lsoda_total}
    if args.dask:
        from distributed import LocalCluster

        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster, tempfile.TemporaryDirectory() as out:
            begun = time.perf_counter()
            report = run_sweep(spec, Path(out) / "sweep", scheduler=cluster.scheduler_address,
                               progress=open("/dev/null", "w"))  # noqa: SIM115
            wall = time.perf_counter() - begun
        print(f"labd sweep on a 2-worker Dask LocalCluster: {wall:.2f} s, "
              f"{report.total / wall:.0f} variants/s, ratio to LSODA {wall / lsoda_total:.4f}")
        figures |= {"sweep_dask_2_workers_s": wall,
                    "sweep_dask_2_workers_variants_per_s": report.total / wall,
                    "sweep_dask_2_workers_to_lsoda_ratio": wall / lsoda_total}
    record.write(figures)


if __name__ == "__main__":
    main()
