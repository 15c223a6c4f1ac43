"""The board's watchdog vent time and the parser fuzzer's throughput, by hand.

    .venv/bin/python benchmarks/board_firmware.py [--trials 40] [--fuzz-seconds 10]

For each board (the Python emulator and the C firmware's host build), ``--trials`` times:
labd's driver clears the faults, sends one SET_VOLTAGES (awaiting its ACK) and goes silent;
the board's watchdog (200 ms) must vent it. Reported, in ms, median / 95th percentile / max:

- ``board``: the board's own record, last feeding command -> outputs at 0 V (firmware: its
  CLOCK_MONOTONIC stamps; emulator: its clock); the protocol allows 200..201 ms;
- ``host``: labd's side, SET_VOLTAGES written -> FAULT report decoded by the driver.

Then the C fuzzer (firmware/host/fuzz.c, ASan + UBSan) for ``--fuzz-seconds``: frames per
second and the summary. A long run: ``--fuzz-seconds 600``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
from pathlib import Path

from _results import Result, spread_ms

REPOSITORY = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPOSITORY / "tests" / "support"))

from boards import FIRMWARE, build_host_firmware, make_board  # noqa: E402

from labd.hardware.board import BoardDriver  # noqa: E402


def summary(values_s: list[float]) -> str:
    ms = sorted(v * 1000 for v in values_s)
    p95 = ms[min(len(ms) - 1, round(0.95 * (len(ms) - 1)))]
    return f"median {statistics.median(ms):7.3f}  p95 {p95:7.3f}  max {ms[-1]:7.3f} ms"


async def vent_times(kind: str, trials: int) -> tuple[list[float], list[float]]:
    board_side: list[float] = []
    host_side: list[float] = []
    with make_board(kind) as board:
        driver = await BoardDriver.open(board.port, watchdog_timeout_s=0.2)
        loop = asyncio.get_running_loop()
        try:
            for _ in range(trials):
                await driver.clear_faults()
                sent_at = loop.time()
                await driver.set_voltages([1.0, 1.0, 1.0])
                await driver.next_fault(2.0)
                host_side.append(loop.time() - sent_at)
                firmware = board.firmware
                vented_at, fed_at = firmware.vented_at, firmware.last_fed_at
                assert vented_at is not None and fed_at is not None
                board_side.append(vented_at - fed_at)
        finally:
            await driver.close()
    return board_side, host_side


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--fuzz-seconds", type=float, default=10.0)
    args = parser.parse_args()
    record = Result("board_firmware")
    figures: dict[str, float | int] = {"trials": args.trials}
    series: dict[str, dict[str, list[float]]] = {"watchdog_vent_ms": {}}
    build_host_firmware()
    print(f"watchdog 200 ms, {args.trials} trials each")
    for kind in ("emulator", "firmware"):
        board_side, host_side = asyncio.run(vent_times(kind, args.trials))
        print(f"  {kind:9s} board: {summary(board_side)}")
        print(f"  {kind:9s} host:  {summary(host_side)}")
        figures |= spread_ms(f"{kind}_board_vent", board_side)
        figures |= spread_ms(f"{kind}_host_vent", host_side)
        series["watchdog_vent_ms"][f"{kind} (board's record)"] = [1e3 * v for v in board_side]
        series["watchdog_vent_ms"][f"{kind} (labd's view)"] = [1e3 * v for v in host_side]
    done = subprocess.run([str(FIRMWARE / "build" / "host" / "fuzz-parser"), "--seconds",
                           str(args.fuzz_seconds)], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        print(f"fuzzer FAILED: {done.stderr}")
        sys.exit(1)
    result = json.loads(done.stdout)
    rate = result["frames"] / result["seconds"]
    print(f"fuzzer: {result['frames']} frames in {result['seconds']:.1f} s "
          f"({rate / 1e6:.2f} M frames/s), no failure; {json.dumps(result)}")
    figures |= {"fuzzer_frames": result["frames"], "fuzzer_seconds": result["seconds"],
                "fuzzer_frames_per_s": rate}
    record.write(figures, series=series)


if __name__ == "__main__":
    main()
