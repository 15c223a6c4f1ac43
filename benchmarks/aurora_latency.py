"""What a USB-serial adapter's latency timer costs a BX poll, with and without asking for 1 ms.

Run by hand:  .venv/bin/python benchmarks/aurora_latency.py [--polls 400]
Writes benchmarks/results/aurora_latency.json.

The Aurora emulator models an FTDI-style adapter (62-byte packets, a free-running latency
timer; 16 ms is FTDI's default). A one-sensor BX reply is 53 bytes: shorter than a packet,
so all of it waits for the timer. For each case the unit is set up by hand (INIT, PHSR,
PINIT, PENA, TSTART, no latencies) and ``BX 0801`` is polled back to back; the round trip
is from the write to the last byte of the reply. The transport asks for low latency as the
driver does (``request_low_latency``), or not.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import platform
import statistics
import time

from _results import Result

from labd.emulators import AuroraEmulator, AuroraEmulatorConfig, sensor_pose_from_bending
from labd.hardware import SerialTransport, open_transport
from labd.hardware.aurora import decode_bx_header, decode_bx_reply, encode_command

POSE = sensor_pose_from_bending(math.radians(20.0), math.radians(30.0), (0.0, 0.0, -200.0))


async def _ask(transport: SerialTransport, name: str, params: str = "") -> bytes:
    await transport.write(encode_command(name, params))
    return await transport.read_until(b"\r", timeout_s=2.0)


async def _bx_round_trip(transport: SerialTransport) -> float:
    started = time.perf_counter()
    await transport.write(encode_command("BX", "0801"))
    header = await transport.read_exactly(6, timeout_s=2.0)
    rest = await transport.read_exactly(decode_bx_header(header) + 2, timeout_s=2.0)
    elapsed = time.perf_counter() - started
    decode_bx_reply(header + rest)
    return elapsed


async def _case(timer_ms: float, low_latency: bool, polls: int) -> dict[str, object]:
    config = AuroraEmulatorConfig(time_scale=0.0, first_frames_missing=0,
                                  usb_latency_timer_ms=timer_ms)
    with AuroraEmulator(lambda: POSE, config) as emulator:
        async with await open_transport(emulator.port) as transport:
            report = await transport.request_low_latency() if low_latency else None
            for name, params in (("INIT", ""), ("PHSR", "02"), ("PINIT", "0A"),
                                 ("PENA", "0AD"), ("TSTART", "")):
                await _ask(transport, name, params)
            times_ms = [1e3 * await _bx_round_trip(transport) for _ in range(polls)]
    times_ms.sort()
    return {
        "adapter_latency_timer_ms": timer_ms,
        "asked_for_low_latency": low_latency,
        "obtained": None if report is None else report.detail,
        "polls": polls,
        "round_trip_ms": {
            "p50": statistics.median(times_ms),
            "p90": times_ms[int(0.9 * (polls - 1))],
            "max": times_ms[-1],
            "mean": statistics.fmean(times_ms),
        },
    }


async def main(polls: int) -> dict[str, object]:
    cases = [await _case(0.0, False, polls), await _case(16.0, False, polls),
             await _case(16.0, True, polls)]
    return {"benchmark": "aurora_latency", "python": platform.python_version(),
            "machine": platform.machine(), "cases": cases}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--polls", type=int, default=400)
    record = Result("aurora_latency")
    result = asyncio.run(main(parser.parse_args().polls))
    figures: dict[str, float] = {}
    for case in result["cases"]:  # type: ignore[attr-defined]
        name = (f"timer_{case['adapter_latency_timer_ms']:g}ms"
                + ("_low_latency_asked" if case["asked_for_low_latency"] else ""))
        for stat in ("p50", "p90", "max"):
            figures[f"{name}_bx_round_trip_{stat}_ms"] = round(case["round_trip_ms"][stat], 3)
    record.write(figures, notes="BX round trips through the emulator's USB-serial adapter "
                 "model: none, a 16 ms latency timer, and the same after asking for low latency")
    for case in result["cases"]:  # type: ignore[attr-defined]
        trip = case["round_trip_ms"]
        print(f"timer {case['adapter_latency_timer_ms']:>4} ms, low latency asked: "
              f"{case['asked_for_low_latency']!s:5}  BX round trip p50 {trip['p50']:.2f} ms, "
              f"p90 {trip['p90']:.2f} ms, max {trip['max']:.2f} ms")
