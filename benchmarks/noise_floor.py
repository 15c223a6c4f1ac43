"""The machine's own timing noise: how long a real-time thread that only spins loses the CPU.

Run by hand:  .venv/bin/python benchmarks/noise_floor.py [--seconds 600]
Under SCHED_FIFO (needs root or CAP_SYS_NICE; else it runs at normal priority and says so) no
normal task of this machine can preempt the thread, so a gap in its clock readings is time the
kernel or the hypervisor took. It spins 9 ms and sleeps 1 ms, to stay under the kernel's
real-time throttle (95 % of each second). Compare the gaps over 25 ms (a control period) with
the soak's overruns (benchmarks/daemon_load.py --soak).
"""

from __future__ import annotations

import argparse
import os
import time

from _results import Result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=600.0)
    args = parser.parse_args()
    record = Result("noise_floor")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
        policy = "SCHED_FIFO 40"
    except OSError as exc:
        policy = f"normal priority (SCHED_FIFO refused: {exc.strerror})"
    gaps: list[float] = []
    last = time.perf_counter()
    end = last + args.seconds
    while last < end:
        burst_end = last + 0.009
        while (now := time.perf_counter()) < burst_end:
            if now - last > 0.003:
                gaps.append(1e3 * (now - last))
            last = now
        time.sleep(0.001)
        now = time.perf_counter()
        if now - last > 0.004:  # the 1 ms sleep came back more than 3 ms late
            gaps.append(1e3 * (now - last - 0.001))
        last = now
    largest = sorted(g for g in gaps if g > 10)[-8:]
    print(f"{policy}, {args.seconds:.0f} s: gaps over 3 ms {len(gaps)}, over 10 ms "
          f"{sum(g > 10 for g in gaps)}, over 25 ms {sum(g > 25 for g in gaps)}; largest "
          + (", ".join(f"{g:.1f}" for g in largest) or "-") + " ms")
    record.write({"seconds": args.seconds, "policy": policy, "gaps_over_3_ms": len(gaps),
                  "gaps_over_10_ms": sum(g > 10 for g in gaps),
                  "gaps_over_25_ms": sum(g > 25 for g in gaps),
                  "largest_gap_ms": max(gaps, default=0.0)})


if __name__ == "__main__":
    main()
