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
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import websockets


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=150.0)
    parser.add_argument("--reads-per-s", type=float, default=2.0)
    parser.add_argument("--every", type=int, default=1)
    args = parser.parse_args()
    port = free_port()
    env = dict(os.environ, LABD_TOKEN="bench",
               LABD_DATA_DIR=tempfile.mkdtemp(prefix="labd-bench-"))
    labd = Path(sys.executable).with_name("labd")
    proc = subprocess.Popen([str(labd), "serve", "--port", str(port), "--no-viz"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        async with httpx.AsyncClient(base_url=base, timeout=10) as http:
            for _ in range(300):
                try:
                    if (await http.get("/api/status")).status_code == 200:
                        break
                except httpx.TransportError:
                    await asyncio.sleep(0.1)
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
                    await asyncio.sleep(1.0 / args.reads_per_s)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=15)


if __name__ == "__main__":
    asyncio.run(main())
