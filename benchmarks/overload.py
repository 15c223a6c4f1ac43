"""Hostile loads against a real `labd serve`: missed ticks and e-stop latency.

Run by hand (loopback only; every load is bounded in count and time):
  .venv/bin/python benchmarks/overload.py [--seconds 15] [--profile sim|emulated]
        [--loads idle,silent,listing,bodies,recordings,websockets,metadata]

First the machine's own noise floor for the same time (benchmarks/noise_floor.py), then each
load in turn against one daemon, RUNNING at theta_d = pi/6, started under `prlimit
--nofile=1024:1024` (the common limit). While a load runs, a prober in a separate process
(so the load generator's own CPU does not delay it) arms, waits 150 ms, e-stops and resets,
five times a second, taking turns between three paths: POST /api/estop on the API's port, POST
/api/estop on the control process's own e-stop port (both on a new connection, raw sockets,
timed from connect to the whole reply; the daemon vents before it replies, so this bounds
request-to-vented) and `labd estop`'s path (the control socket, no HTTP). Missed ticks are the
loop's overrun count over the load.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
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
from _results import Result
from _serve import TOKEN, free_port, wait_ready

HEADERS = {"Authorization": f"Bearer {TOKEN}"}
LOADS = ("idle", "silent", "listing", "bodies", "recordings", "websockets", "metadata")


PATHS = (("http_ms", "API port"), ("door_ms", "e-stop port"), ("socket_ms", "labd estop"))
# Request to vented (the control process's CLOCK_MONOTONIC at the vent, in the reply).
TO_VENT = tuple((key.replace("_ms", "_vent_ms"), f"{label} to vent") for key, label in PATHS)
PROBER_PRIORITY = 30  # below the loop's 40


def summary(values: list[float], sep: str = "/") -> str:
    if not values:
        return "-"
    return (f"{statistics.median(values):.2f}{sep}{percentile(values, 99):.2f}{sep}"
            f"{max(values):.2f} (n {len(values)})")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


# -- the prober (a child process) ---------------------------------------------------------


def post_raw(port: int, path: str) -> tuple[float, bytes]:
    """POST on a new loopback connection, timed from connect to the whole reply (ms).

    A raw socket rather than httpx: the client's own Python (1-2 ms a request for httpx on a
    loaded machine) is not the daemon's latency.
    """
    request = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\n"
               "Connection: close\r\n\r\n").encode()
    t0 = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(request)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    return 1e3 * (time.perf_counter() - t0), reply


def probe(base: str, data_dir: str, seconds: float) -> None:
    from labd.daemon.channel import control_socket_path, send_estop

    socket_path = control_socket_path(Path(data_dir))
    try:  # the time measured is then the daemon's, not this prober's wait for a core
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PROBER_PRIORITY))
    except OSError as exc:
        print(f"prober at normal priority ({exc.strerror})", file=sys.stderr)
    times: dict[str, list[float]] = {key: [] for key, _ in PATHS + TO_VENT}
    api_port = int(base.rsplit(":", 1)[1])
    # A fresh connection per request, as a press of the button after a while would make:
    # under the silent-connection load an idle keep-alive connection is the first evicted.
    fresh = httpx.Limits(max_keepalive_connections=0)
    with httpx.Client(base_url=base, headers=HEADERS, timeout=10, limits=fresh) as http:
        door_port = int(http.get("/api/status").json()["control"]["estop_door"]["port"])
        end = time.monotonic() + seconds
        turn = 0
        while time.monotonic() < end:
            http.post("/api/arm")
            time.sleep(0.15)
            path = ("http_ms", "door_ms", "socket_ms")[turn % 3]
            sent = time.monotonic()
            if path == "socket_ms":
                t0 = time.perf_counter()
                reply = send_estop(socket_path, "overload probe")
                times[path].append(1e3 * (time.perf_counter() - t0))
                result = reply["result"]
            else:
                ms, raw = post_raw(api_port if path == "http_ms" else door_port, "/api/estop")
                times[path].append(ms)
                assert raw.startswith(b"HTTP/1.1 200"), raw[:200]
                result = json.loads(raw.split(b"\r\n\r\n", 1)[1])
            assert result["state"] == "ESTOP", result
            times[path.replace("_ms", "_vent_ms")].append(
                1e3 * (result["vented_monotonic_s"] - sent))
            turn += 1
            http.post("/api/estop/reset")
            time.sleep(0.05)
    print(json.dumps(times))


# -- the loads ------------------------------------------------------------------------------


async def load_silent(port: int, stop: asyncio.Event) -> str:
    held: list[socket.socket] = []
    opened = 0
    while not stop.is_set():
        held = [s for s in held if _open(s)]
        while len(held) < 1100:
            s = socket.socket()
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", port))
            held.append(s)
            opened += 1
        await asyncio.sleep(0.2)
    for s in held:
        s.close()
    return f"{opened} silent connections opened (1100 held)"


def _open(s: socket.socket) -> bool:
    try:
        if s.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b"":
            s.close()
            return False
    except BlockingIOError:
        return True
    except OSError:
        s.close()
        return False
    return True


async def load_listing(base: str, stop: asyncio.Event) -> str:
    calls = 0
    times: list[float] = []

    async def client() -> None:
        nonlocal calls
        async with httpx.AsyncClient(base_url=base, timeout=30) as http:
            while not stop.is_set():
                t0 = time.perf_counter()
                reply = await http.get("/api/runs")
                times.append(1e3 * (time.perf_counter() - t0))
                assert reply.status_code == 200
                calls += 1

    await asyncio.gather(client(), client())
    return f"{calls} listings of 1000 runs, median {statistics.median(times):.1f} ms"


async def load_bodies(port: int, stop: asyncio.Event) -> str:
    refused = 0
    size = 100 * 1024 * 1024
    head = (f"PUT /api/setpoint HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}"
            f"\r\nContent-Type: application/json\r\nContent-Length: {size}\r\n\r\n").encode()
    chunk = b" " * (1 << 20)
    while not stop.is_set():
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(head)
        try:
            for _ in range(100):  # up to 100 MiB, until the daemon answers and closes
                writer.write(chunk)
                await writer.drain()
                if reader.at_eof() or reader._buffer:  # type: ignore[attr-defined]
                    break
            line = await asyncio.wait_for(reader.readline(), 10)
            refused += line.startswith(b"HTTP/1.1 413")
        except (ConnectionError, TimeoutError):
            refused += 1
        writer.close()
    return f"{refused} bodies of 100 MB refused"


async def load_recordings(base: str, stop: asyncio.Event) -> str:
    count = 0
    async with httpx.AsyncClient(base_url=base, headers=HEADERS, timeout=30) as http:
        while not stop.is_set() and count < 40:
            await http.post("/api/runs", json={"note": "churn"})
            await http.post("/api/runs/current/stop")
            count += 1
        status = (await http.get("/api/status")).json()
    return f"{count} recordings started and stopped; figures {status['api']['figures']}"


async def load_websockets(base: str, stop: asyncio.Event) -> str:
    url = base.replace("http", "ws") + "/ws/telemetry"
    accepted = refused = 0

    async def client() -> None:
        nonlocal accepted, refused
        while not stop.is_set():
            try:
                async with websockets.connect(url, open_timeout=10) as ws:
                    await ws.recv()
                    accepted += 1
                    while not stop.is_set():
                        await asyncio.wait_for(ws.recv(), 5)
            except websockets.ConnectionClosed:
                refused += 1
                await asyncio.sleep(1.0)
            except (OSError, TimeoutError, websockets.InvalidHandshake):
                await asyncio.sleep(1.0)  # a handshake cut short by the connection guard

    await asyncio.gather(*(client() for _ in range(300)))
    return f"300 clients: {accepted} streams accepted, {refused} refusals"


async def load_metadata(base: str, stop: asyncio.Event) -> str:
    polls = 0
    async with httpx.AsyncClient(base_url=base, headers=HEADERS, timeout=30) as http:
        meta = {"blob": "m" * (60 * 1024)}
        reply = await http.post("/api/runs", json={"metadata": meta})
        assert reply.status_code == 201, reply.text
        try:
            refused: int | str = (await http.post("/api/runs", content=json.dumps(
                {"metadata": {"blob": "m" * (5 << 20)}}),
                headers={"Content-Type": "application/json"})).status_code
        except httpx.TransportError as exc:  # the lingering close failed: the 413 was lost
            refused = f"the connection closed ({type(exc).__name__})"
        while not stop.is_set():
            await http.get("/api/status")
            polls += 1
        await http.post("/api/runs/current/stop")
    return f"a 5 MB metadata start got {refused}; {polls} status polls with a 60 KiB run open"


# -- the run ---------------------------------------------------------------------------------


def fabricate_runs(data: Path, count: int) -> None:
    runs = data / "runs"
    for i in range(count):
        stamp = time.gmtime(1_700_000_000 + 60 * i)
        run_id = f"{time.strftime('%Y%m%dT%H%M%SZ', stamp)}-{i:04x}"
        folder = runs / run_id
        folder.mkdir(parents=True)
        started = time.strftime("%Y-%m-%dT%H:%M:%S+00:00", stamp)
        (folder / "metadata.json").write_text(json.dumps({"id": run_id, "started_at": started}))
        (folder / "exit.json").write_text(json.dumps({"status": "stopped", "rows_written": 0}))
        (folder / "samples.csv").write_text("t\n")


def noise_floor(seconds: float) -> str:
    script = Path(__file__).with_name("noise_floor.py")
    out = subprocess.run([sys.executable, str(script), "--seconds", str(seconds)],
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()


async def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--profile", default="sim")
    parser.add_argument("--loads", default=",".join(LOADS))
    parser.add_argument("--probe", nargs=3, metavar=("URL", "DATA", "SECONDS"))
    args = parser.parse_args()
    if args.probe:
        probe(args.probe[0], args.probe[1], float(args.probe[2]))
        return
    loads = args.loads.split(",")
    record = Result("overload")
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 8192), hard))
    print(f"noise floor, {args.seconds:g} s:\n{noise_floor(args.seconds)}\n")
    data = Path(tempfile.mkdtemp(prefix="labd-overload-"))
    fabricate_runs(data, 1000)
    port = free_port()
    labd = Path(sys.executable).with_name("labd")
    env = dict(os.environ, LABD_TOKEN=TOKEN, LABD_DATA_DIR=str(data))
    proc = subprocess.Popen(["prlimit", "--nofile=1024:1024", "--", str(labd), "serve",
                             "--profile", args.profile, "--port", str(port), "--no-viz"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    rows = []
    try:
        async with httpx.AsyncClient(base_url=base, headers=HEADERS, timeout=30) as http:
            await wait_ready(http)
            await http.put("/api/setpoint", json={"theta_rad": 0.5236})
            for name in loads:
                stop = asyncio.Event()
                before = (await http.get("/api/status")).json()["timing"]["overruns"]
                prober = await asyncio.create_subprocess_exec(
                    sys.executable, __file__, "--probe", base, str(data), str(args.seconds),
                    stdout=asyncio.subprocess.PIPE)
                generator = {
                    "idle": lambda s: asyncio.sleep(0, "no load"),
                    "silent": lambda s: load_silent(port, s),
                    "listing": lambda s: load_listing(base, s),
                    "bodies": lambda s: load_bodies(port, s),
                    "recordings": lambda s: load_recordings(base, s),
                    "websockets": lambda s: load_websockets(base, s),
                    "metadata": lambda s: load_metadata(base, s),
                }[name](stop)
                load = asyncio.ensure_future(generator)
                out, _ = await prober.communicate()
                stop.set()
                note = await load
                await asyncio.sleep(0.5)
                status = (await http.get("/api/status")).json()
                missed = status["timing"]["overruns"] - before
                result = json.loads(out)
                rows.append((name, missed, result, note))
                print(f"{name}: {missed} missed ticks; e-stop p50/p99/max ms: "
                      + "; ".join(f"{label} {summary(result[key])}"
                                  for key, label in PATHS + TO_VENT)
                      + f"; {note}", flush=True)
            final = (await http.get("/api/status")).json()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    print("\n| load | missed ticks | " + " | ".join(
        f"{label} p50 / p99 / max [ms]" for _, label in PATHS + TO_VENT) + " |")
    print("|---|---|" + "---|" * len(PATHS + TO_VENT))
    for name, missed, result, _ in rows:
        print(f"| {name} | {missed} | "
              + " | ".join(summary(result[key], " / ") for key, _ in PATHS + TO_VENT) + " |")
    print(json.dumps({"realtime": final["realtime"], "timing": final["timing"]}))
    figures: dict[str, float | int] = {"seconds_per_load": args.seconds}
    for name, missed, result, _ in rows:
        figures[f"{name}_missed_ticks"] = missed
        for key, _ in PATHS + TO_VENT:
            if result[key]:
                stem = f"{name}_{key.removesuffix('_ms')}"
                figures[f"{stem}_median_ms"] = statistics.median(result[key])
                figures[f"{stem}_p99_ms"] = percentile(result[key], 99)
                figures[f"{stem}_max_ms"] = max(result[key])
    record.write(figures)


if __name__ == "__main__":
    asyncio.run(main())
