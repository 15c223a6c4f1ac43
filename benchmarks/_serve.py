"""A `labd serve` subprocess for the benchmarks: free loopback port, own data folder, token."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import httpx

TOKEN = "bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_serve(profile: str = "sim", extra_args: tuple[str, ...] = ()
                ) -> tuple[subprocess.Popen[bytes], str, Path]:
    """Start the daemon; returns the process, its base URL and its data folder."""
    port = free_port()
    data = Path(tempfile.mkdtemp(prefix="labd-bench-"))
    env = dict(os.environ, LABD_TOKEN=TOKEN, LABD_DATA_DIR=str(data))
    labd = Path(sys.executable).with_name("labd")
    proc = subprocess.Popen([str(labd), "serve", "--profile", profile, "--port", str(port),
                             "--no-viz", *extra_args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    return proc, f"http://127.0.0.1:{port}", data


async def wait_ready(http: httpx.AsyncClient, timeout_s: float = 30.0) -> None:
    """Until GET /api/status answers 200."""
    async with asyncio.timeout(timeout_s):
        while True:
            try:
                if (await http.get("/api/status")).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            await asyncio.sleep(0.1)
