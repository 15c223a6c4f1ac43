"""ACK latency of the three boards, and the emulated chip's CPU cost per frame, by hand.

    .venv/bin/python benchmarks/board_lpc1768.py [--frames 200] [--json FILE]

For each board (the Python emulator, the C firmware's host build, the LPC1768 binary on the
emulated chip, tests/support/lpc1768.py), labd's driver sends ``--frames`` SET_VOLTAGES one
after the other, each awaiting its ACK: the time from write to decoded ACK, median / 95th
percentile / max in ms. An ACK on the real chip takes about 3 ms of line time (11 bytes in,
22 out at 115200 baud). For the emulated chip also the CPU time its process used per frame
(from /proc: user + system). ``--json FILE`` writes the numbers.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPOSITORY / "tests" / "support"))

from boards import make_board  # noqa: E402

from labd.hardware.board import BoardDriver  # noqa: E402


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def latencies(kind: str, frames: int) -> dict[str, float]:
    with make_board(kind) as board:
        driver = await BoardDriver.open(board.port, watchdog_timeout_s=1.0, ack_timeout_s=1.0)
        try:
            await driver.clear_faults()
            process = getattr(board, "_process", None)
            cpu_before = cpu_seconds(process.pid) if process is not None else 0.0
            samples = []
            for i in range(frames):
                sent = time.monotonic()
                await driver.set_voltages([1.0, 0.5 + 0.001 * (i % 100), 0.2])
                samples.append(time.monotonic() - sent)
            cpu = cpu_seconds(process.pid) - cpu_before if process is not None else 0.0
        finally:
            await driver.close()
    ms = sorted(s * 1000 for s in samples)
    return {"median_ms": statistics.median(ms),
            "p95_ms": ms[min(len(ms) - 1, round(0.95 * (len(ms) - 1)))],
            "max_ms": ms[-1], "board_process_cpu_ms_per_frame": 1000 * cpu / frames}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = {"frames": args.frames, "load_average": os.getloadavg()[0], "boards": {}}
    for kind in ("emulator", "firmware", "lpc1768"):
        result = asyncio.run(latencies(kind, args.frames))
        results["boards"][kind] = result
        print(f"  {kind:9s} ACK latency median {result['median_ms']:7.2f}  "
              f"p95 {result['p95_ms']:7.2f}  max {result['max_ms']:7.2f} ms; board process "
              f"{result['board_process_cpu_ms_per_frame']:.2f} ms CPU per frame")
    print(f"load average {results['load_average']:.1f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
