"""Wall time of the Fig. 2 scenario: labd's ROS2 integrator vs a plain explicit RK23.

Run by hand:  .venv/bin/python benchmarks/integrator.py [--repeat 5]
Both integrate the same closed-loop equations (plant (2) with the law's state); RK23 is
scipy's Bogacki-Shampine pair, the analogue of MATLAB's ode23 that the paper used.
Reports medians over the repeats, measured in one run, and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

from labd.scenarios import load_scenario, paper_scenarios_dir, run_scenario


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--scenario", default="fig2b_pid_ki10")
    args = parser.parse_args()
    scenario = load_scenario(paper_scenarios_dir() / f"{args.scenario}.toml")
    results = {}
    for solver, repeats in (("ros2", args.repeat), ("rk23", 1)):
        variant = scenario.model_copy(update={"solver": solver})
        walls, overshoot, evaluations = [], 0.0, 0
        for _ in range(repeats):
            started = time.perf_counter()
            result = run_scenario(variant)
            walls.append(time.perf_counter() - started)
            overshoot = result.summary["overshoot_pct"]
            evaluations = result.summary["rhs_evaluations"]
        results[solver] = statistics.median(walls)
        print(f"{solver:5s} median wall {results[solver]:8.3f} s over {repeats} run(s), "
              f"{evaluations} right-hand-side evaluations, overshoot {overshoot:.2f} %")
    print(f"ratio rk23 / ros2: {results['rk23'] / results['ros2']:.1f}x")


if __name__ == "__main__":
    main()
