"""Per-tick cost of the sim rig's plant stepping (``SimRig.advance``), as the 40 Hz loop calls it.

Run by hand:  .venv/bin/python benchmarks/sim_tick.py [--ticks 2000] [--paced-ticks 800]
The sim profile's prototype under law (29)'s kind of input: the chamber pressures are set
every tick (a slow sine), the regulators lag them, the plant follows. Reports the median, p99
and max of ``advance`` alone, twice:

- back to back: the ticks one after another, the caches warm (what the code costs);
- paced: one tick per loop period, waiting as the daemon's loop does (asyncio-like sleep to
  2 ms before the deadline, then spinning), at SCHED_FIFO priority when allowed (as the
  control process takes it). Other processes run in between and evict the caches, so on a
  shared machine this is what a tick costs the loop without a rehearsal;
- paced and rehearsed: ``SimRig.rehearse`` (the same compiled step on a scratch copy of the
  state) 2 ms before each deadline, as the daemon's loop does.

And, for comparison, the previous ROS2 stepping (five 5 ms sub-steps of the zero-order-hold
regulator model, ten ROS2 steps per tick), back to back.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
from _results import Result, spread_ms

from labd.model import Chain, planar_moment
from labd.plant import Plant
from labd.profiles import load_profile
from labd.rig import SimRig

#: The loop's spin before each deadline (labd.daemon's Daemon.run) [s].
SPIN_S = 0.002


def percentiles(samples: list[float]) -> str:
    a = np.array(samples) * 1e3
    return (f"median {np.median(a):.3f} ms  p99 {np.percentile(a, 99):.3f} ms  "
            f"max {a.max():.3f} ms")


def run(rig: SimRig, ticks: int, period: float, paced: bool,
        rehearsed: bool = False) -> list[float]:
    costs = []
    for k in range(ticks):
        rig.actuate(np.array([0.0, 1.0 + 0.8 * math.sin(k / 40), 1.0]))
        if paced:
            time.sleep(period - SPIN_S)
            deadline = time.perf_counter() + SPIN_S
            if rehearsed:  # as the daemon's loop does (Daemon.rehearse)
                rig.rehearse((k + 1) * period)
            while time.perf_counter() < deadline:
                pass
        started = time.perf_counter()
        rig.advance((k + 1) * period)
        costs.append(time.perf_counter() - started)
    return costs


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--paced-ticks", type=int, default=800)
    args = parser.parse_args()
    record = Result("sim_tick")
    profile = load_profile("sim")
    p = profile.plant
    chain = Chain.of_plant(p)
    period = 1.0 / profile.loop.rate_hz
    c = profile.actuation.moment_per_bar_n_m
    lag = profile.emulator.regulator_lag_s
    noise = profile.emulator.tracker_noise_deg_rms
    rig = SimRig(chain, moment_per_bar_n_m=c, regulator_lag_s=lag, noise_deg_rms=noise, seed=1)
    costs = run(rig, args.ticks, period, paced=False)
    figures = spread_ms("advance_back_to_back", costs)
    print(f"SimRig.advance back to back, {args.ticks} ticks: {percentiles(costs)}; "
          f"final theta {rig.plant.theta:.4f} rad, "
          f"{rig.plant.rhs_evaluations / args.ticks:.1f} right-hand sides a tick")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
        fifo, priority = True, "SCHED_FIFO 40"
    except (AttributeError, OSError):
        fifo, priority = False, "normal priority (SCHED_FIFO refused)"
    rig = SimRig(chain, moment_per_bar_n_m=c, regulator_lag_s=lag, noise_deg_rms=noise, seed=1)
    costs = run(rig, args.paced_ticks, period, paced=True)
    rig = SimRig(chain, moment_per_bar_n_m=c, regulator_lag_s=lag, noise_deg_rms=noise, seed=1)
    rehearsed = run(rig, args.paced_ticks, period, paced=True, rehearsed=True)
    if fifo:  # the comparison below need not starve the machine
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    print(f"SimRig.advance paced at {1 / period:g} Hz, {priority}, {args.paced_ticks} ticks: "
          f"{percentiles(costs)}")
    print(f"the same, rehearsed 2 ms before each deadline (SimRig.rehearse): "
          f"{percentiles(rehearsed)}")
    figures |= spread_ms("advance_paced", costs) | spread_ms("advance_paced_rehearsed", rehearsed)
    figures["paced_under_sched_fifo"] = fifo
    old = Plant(chain, max_step_s=2.5e-3)
    pressures, costs = np.zeros(3), []
    for k in range(min(args.ticks, 500)):
        target = np.array([0.0, 1.0 + 0.8 * math.sin(k / 40), 1.0])
        started = time.perf_counter()
        decay = math.exp(-0.005 / lag)
        for _ in range(round(period / 0.005)):
            pressures = target + (pressures - target) * decay
            old.step(planar_moment(pressures, c, 0.0), 0.005)
        costs.append(time.perf_counter() - started)
    print(f"previous ROS2 stepping, {len(costs)} ticks back to back: {percentiles(costs)}; "
          f"theta {old.theta:.4f} rad")
    figures |= spread_ms("ros2_stepping_back_to_back", costs)
    record.write(figures)


if __name__ == "__main__":
    main()
