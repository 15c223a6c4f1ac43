"""Wall time of the Fig. 2 PID scenario: labd's default solver against plain scipy.

Run by hand:  .venv/bin/python benchmarks/integrator.py [--repeat 5]

Side by side in one run, on the same closed-loop equations (plant (2) with the PID's integral):

- ``lsoda``: a plain ``solve_ivp(method="LSODA", rtol=1e-6, atol=1e-9)`` of those equations,
  written directly with numpy and labd.model's M(q) and dH/dq, sampled on the same 10 ms grid;
- ``radau``: labd's Radau mode (scipy's Radau IIA on the Python law, restarted every sample);
- ``labd``: the default solver (compiled Rodas3), its ``solver_wall_s``, warm;
- ``labd cold``: a fresh process with the compiled code already cached (first use loads it),
  and a fresh process with an empty cache (compiles: what a fresh clone pays once).

Reports medians over the repeats and the ratio labd / lsoda. Then, with ``--sliding``
alone or after the above, the PID sliding along its input limit (0.4 s,
0 <= u <= 0.6) by scipy's Radau and RK23 on the Python law, in modes with located
switches, against the default solver: median wall time, right-hand sides and RMS distance.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
from _lsoda import pid_theta_lsoda
from _results import Result

from labd.control import OutputLimits, PIDController
from labd.core import Reference
from labd.model import Chain, Disturbance
from labd.scenarios import (
    SolverName,
    load_scenario,
    paper_scenarios_dir,
    run_scenario,
    simulate,
)

_COLD = """
import json, time
started = time.perf_counter()
from labd.scenarios import load_scenario, run_scenario
result = run_scenario(load_scenario({path!r}))
print(json.dumps({{"process_s": time.perf_counter() - started,
                  "load_s": result.summary["solver_load_s"],
                  "wall_s": result.summary["solver_wall_s"]}}))
"""


def plain_lsoda(path: str) -> tuple[float, float]:
    """Wall time and overshoot of a plain LSODA solve of the scenario's PID loop."""
    scenario = load_scenario(path)
    theta, wall = pid_theta_lsoda(scenario)
    theta_d = scenario.setpoint.theta
    return wall, float(max(0.0, (theta.max() - theta_d) / theta_d * 100))


def cold(path: str, cache_dir: str | None) -> dict[str, float]:
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run([sys.executable, "-c", _COLD.format(path=path)], env=env,
                         capture_output=True, text=True, check=True).stdout
    result: dict[str, float] = json.loads(out.strip().splitlines()[-1])
    return result


def sliding(repeat: int) -> dict[str, float | int | str]:
    """The sliding PID of the solver's docs (tests/scenarios/test_solver_property.py's case)."""
    chain = Chain.paper(2, length=0.1, mass=1.5, stiffness=5.0, damping=0.01)
    disturbance = Disturbance("tip_moment", -0.198, onset_s=0.05)
    reference = Reference(theta_d=1.05)
    duration = 0.4

    def run(solver: SolverName) -> tuple[float, int, np.ndarray, str]:
        pid = PIDController(Kp=0.83, Kv=0.025, Ki=19.34, limits=OutputLimits(0.0, 0.6))
        started = time.perf_counter()
        trajectory = simulate(chain, disturbance, pid, reference, duration, solver=solver)
        wall = time.perf_counter() - started
        return wall, trajectory.rhs_evaluations, trajectory.theta, trajectory.status

    run("rodas3")  # load the compiled solver first
    walls: dict[SolverName, list[float]] = {"rodas3": [], "radau": [], "rk23": []}
    results = {}
    for _ in range(repeat):  # interleaved, so all see the same machine load
        for solver, times in walls.items():
            wall, evaluations, theta, status = run(solver)
            times.append(wall)
            results[solver] = (evaluations, theta, status)
    print(f"sliding PID: {duration:g} s simulated, whole simulate() call")
    default_theta = results["rodas3"][1]
    figures: dict[str, float | int | str] = {}
    for solver, times in walls.items():
        evaluations, theta, status = results[solver]
        distance = float(np.sqrt(np.mean((theta - default_theta) ** 2)))
        print(f"{solver:6} median {statistics.median(times):8.4f} s over {repeat} runs, "
              f"{evaluations} right-hand sides, status {status}, "
              f"RMS theta - rodas3 {distance:.2g} rad")
        figures[f"sliding_{solver}_median_s"] = statistics.median(times)
        figures[f"sliding_{solver}_rhs_evaluations"] = evaluations
        figures[f"sliding_{solver}_status"] = status
        if solver != "rodas3":
            figures[f"sliding_{solver}_rms_from_rodas3_rad"] = distance
    return figures


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--scenario", default="fig2b_pid_ki10")
    parser.add_argument("--no-compile", action="store_true",
                        help="skip the empty-cache run (it compiles for tens of seconds)")
    parser.add_argument("--sliding", action="store_true",
                        help="only the sliding PID (scipy's solvers in modes)")
    args = parser.parse_args()
    if args.sliding:
        Result("integrator_sliding").write(sliding(args.repeat))
        return
    record = Result("integrator")
    path = str(paper_scenarios_dir() / f"{args.scenario}.toml")
    scenario = load_scenario(path)
    run_scenario(scenario)  # load the compiled solver once before timing it warm

    lsoda, labd = [], []
    for _ in range(args.repeat):  # interleaved, so both see the same machine load
        wall, lsoda_overshoot = plain_lsoda(path)
        lsoda.append(wall)
        result = run_scenario(scenario)
        labd.append(result.summary["solver_wall_s"])
    radau = run_scenario(scenario.model_copy(update={"solver": "radau"}))
    print(f"scenario {args.scenario}: {scenario.duration_s:g} s simulated, "
          f"{round(scenario.duration_s / scenario.sample_period_s) + 1} samples")
    print(f"lsoda  median {statistics.median(lsoda):8.4f} s over {args.repeat} runs, "
          f"overshoot {lsoda_overshoot:.3f} %")
    print(f"radau         {radau.summary['solver_wall_s']:8.4f} s (1 run), "
          f"overshoot {radau.summary['overshoot_pct']:.3f} %")
    print(f"labd   median {statistics.median(labd):8.4f} s over {args.repeat} runs, "
          f"overshoot {result.summary['overshoot_pct']:.3f} %, "
          f"{result.summary['rhs_evaluations']} right-hand sides")
    print(f"ratio labd / lsoda: {statistics.median(labd) / statistics.median(lsoda):.2f}")
    cached = cold(path, None)
    print(f"labd cold, cache present: load {cached['load_s']:.3f} s, "
          f"solve {cached['wall_s']:.4f} s, whole process {cached['process_s']:.2f} s")
    figures: dict[str, float | int | str] = {
        "scenario": args.scenario,
        "simulated_s": scenario.duration_s,
        "repeats": args.repeat,
        "lsoda_median_s": statistics.median(lsoda),
        "radau_s": radau.summary["solver_wall_s"],
        "labd_median_s": statistics.median(labd),
        "labd_rhs_evaluations": result.summary["rhs_evaluations"],
        "labd_to_lsoda_ratio": statistics.median(labd) / statistics.median(lsoda),
        "overshoot_lsoda_pct": lsoda_overshoot,
        "overshoot_labd_pct": result.summary["overshoot_pct"],
        "cold_cached_load_s": cached["load_s"],
        "cold_cached_process_s": cached["process_s"],
    }
    if not args.no_compile:
        with tempfile.TemporaryDirectory() as empty:
            fresh = cold(path, empty)
        print(f"labd cold, empty cache: compile {fresh['load_s']:.1f} s, "
              f"solve {fresh['wall_s']:.4f} s, whole process {fresh['process_s']:.1f} s")
        figures["cold_empty_cache_compile_s"] = fresh["load_s"]
        figures["cold_empty_cache_process_s"] = fresh["process_s"]
    figures.update(sliding(args.repeat))
    record.write(figures, series={"wall_s": {"lsoda": lsoda, "labd": labd}})


if __name__ == "__main__":
    main()
