"""How old the ticks are that a slow WebSocket client receives.

Run by hand:  .venv/bin/python benchmarks/slow_client.py [--seconds 150] [--reads-per-s 2]
              [--every N]
Starts `labd serve` (sim), connects one client to /ws/telemetry[?every=N] that reads
``--reads-per-s`` messages a second (its library reads ahead at most 4), and every 10 s prints
the tick it just received against the daemon's tick count.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import time

import httpx
import websockets
from _results import Result
from _serve import start_serve, wait_ready


async def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=150.0)
    parser.add_argument("--reads-per-s", type=float, default=2.0)
    parser.add_argument("--every", type=int, default=1)
    args = parser.parse_args()
    record = Result("slow_client")
    ages: list[float] = []
    times: list[float] = []
    proc, base, _ = start_serve()
    try:
        async with httpx.AsyncClient(base_url=base, timeout=10) as http:
            await wait_ready(http)
            url = base.replace("http", "ws") + f"/ws/telemetry?every={args.every}"
            async with websockets.connect(url, max_queue=4, ping_interval=None) as ws:
                started, reported = time.monotonic(), -10.0
                while (elapsed := time.monotonic() - started) < args.seconds:
                    tick = json.loads(await ws.recv())["tick"]
                    if elapsed - reported >= 10.0:
                        reported = elapsed
                        now = (await http.get("/api/status")).json()["timing"]["ticks"]
                        print(f"{elapsed:6.1f} s: received tick {tick}, daemon at tick {now}: "
                              f"{(now - tick) / 40:.1f} s old", flush=True)
                        times.append(elapsed)
                        ages.append((now - tick) / 40)
                    await asyncio.sleep(1.0 / args.reads_per_s)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=15)
    record.write({"seconds": args.seconds, "reads_per_s": args.reads_per_s,
                  "every": args.every, "last_tick_age_s": ages[-1] if ages else None,
                  "largest_tick_age_s": max(ages, default=None)},
                 series={"tick_age_s": {"t_s": times, "age_s": ages}})


if __name__ == "__main__":
    asyncio.run(main())
