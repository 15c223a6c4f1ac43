"""How much faster than real time the experiments run through the daemon's loop.

Run by hand:  .venv/bin/python benchmarks/experiments.py [--repeats 5] [NAME ...]
Each named experiment (default: the Fig. 10 and 11 ones) runs ``--repeats`` times in this
process (no pool); reports per experiment the simulated seconds (rest and steps, at 40 Hz),
the median wall time, the ratio, and the median cost of one tick.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _results import Result

from labd.experiments import experiments_dir, load_experiment, run_experiment

DEFAULT = ["fig10_compact_alpha20", "fig10_pid_ki10", "fig10_pid_ki20",
           "fig11_compact_alpha10", "fig11_pid_ki10"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("names", nargs="*", default=DEFAULT)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    record = Result("experiments")
    figures: dict[str, float] = {}
    run_experiment(load_experiment(experiments_dir() / f"{args.names[0]}.toml"))  # warm
    for name in args.names:
        experiment = load_experiment(experiments_dir() / f"{name}.toml")
        protocol = experiment.protocol
        simulated = (len(protocol.setpoints_rad) * protocol.repeats
                     * (protocol.rest_s + protocol.step_s))
        walls = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            run_experiment(experiment, name)
            walls.append(time.perf_counter() - started)
        wall = statistics.median(walls)
        ticks = simulated / 0.025
        print(f"{name}: {simulated:g} s simulated in {wall:.3f} s (median of {args.repeats}): "
              f"{simulated / wall:.0f}x real time, {1e3 * wall / ticks:.3f} ms a tick")
        figures[f"{name}_simulated_s"] = simulated
        figures[f"{name}_wall_median_s"] = wall
        figures[f"{name}_faster_than_real_time_ratio"] = simulated / wall
        figures[f"{name}_tick_ms"] = 1e3 * wall / ticks
    record.write(figures)


if __name__ == "__main__":
    main()
