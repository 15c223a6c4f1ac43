"""Load benchmark: `labd serve` on the sim profile, 10 WebSocket clients, 60 s RUNNING.

Run by hand:  .venv/bin/python benchmarks/daemon_load.py [--seconds 60] [--clients 10]
Reports the loop's own period error, compute time and sensor-to-actuator latency
(p50/p99/max from GET /api/status), overruns, messages the clients received, and the
e-stop round trip (POST /api/estop until its reply: the daemon vents before replying),
measured from this process over loopback, repeated after the load phase.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import websockets

TOKEN = "bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def client(url: str, stop: asyncio.Event, counts: list[int], index: int) -> None:
    async with websockets.connect(url) as ws:
        while not stop.is_set():
            try:
                await asyncio.wait_for(ws.recv(), timeout=1.0)
                counts[index] += 1
            except TimeoutError:
                continue


async def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--clients", type=int, default=10)
    parser.add_argument("--profile", default="sim")
    args = parser.parse_args()
    port = free_port()
    data = Path(tempfile.mkdtemp(prefix="labd-bench-"))
    env = dict(os.environ, LABD_TOKEN=TOKEN, LABD_DATA_DIR=str(data))
    labd = Path(sys.executable).with_name("labd")
    proc = subprocess.Popen([str(labd), "serve", "--profile", args.profile, "--port", str(port),
                             "--no-viz"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {TOKEN}"}
    try:
        async with httpx.AsyncClient(base_url=base, headers=headers, timeout=5) as http:
            for _ in range(300):
                try:
                    if (await http.get("/api/status")).status_code == 200:
                        break
                except httpx.TransportError:
                    await asyncio.sleep(0.1)
            await http.put("/api/setpoint", json={"theta_rad": 0.5236})
            await http.post("/api/arm")
            stop = asyncio.Event()
            counts = [0] * args.clients
            tasks = [asyncio.create_task(client(base.replace("http", "ws") + "/ws/telemetry",
                                                stop, counts, i)) for i in range(args.clients)]
            started = time.monotonic()
            ticks0 = (await http.get("/api/status")).json()["timing"]["ticks"]
            while time.monotonic() - started < args.seconds:
                await asyncio.sleep(1.0)
                theta = 0.5236 if int(time.monotonic() - started) % 10 < 5 else 0.3927
                await http.put("/api/setpoint", json={"theta_rad": theta})
            status = (await http.get("/api/status")).json()
            stop.set()
            await asyncio.gather(*tasks)
            elapsed = time.monotonic() - started
            round_trips = []
            for _ in range(20):
                t0 = time.perf_counter()
                reply = await http.post("/api/estop")
                round_trips.append(1e3 * (time.perf_counter() - t0))
                assert reply.json()["state"] == "ESTOP"
                await http.post("/api/estop/reset")
                await http.post("/api/arm")
                await asyncio.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=15)
    timing = status["timing"]
    print(f"profile {args.profile}, {args.clients} WebSocket clients, {elapsed:.0f} s RUNNING "
          f"(state {status['state']})")
    print(f"ticks {timing['ticks'] - ticks0} ({(timing['ticks'] - ticks0) / elapsed:.2f} Hz), "
          f"overruns {timing['overruns']}")
    for key in ("period_error_ms", "compute_ms", "latency_ms"):
        v = timing[key]
        print(f"{key:16s} p50 {v['p50']:.3f}  p99 {v['p99']:.3f}  max {v['max']:.3f}")
    print(f"messages per client: min {min(counts)}, max {max(counts)} "
          f"(ticks {timing['ticks'] - ticks0})")
    round_trips.sort()
    print(f"e-stop round trip ms: median {statistics.median(round_trips):.2f}, "
          f"p95 {round_trips[int(0.95 * len(round_trips)) - 1]:.2f}, max {round_trips[-1]:.2f}")
    print(json.dumps({"faults": status["faults"]}))


if __name__ == "__main__":
    asyncio.run(main())
