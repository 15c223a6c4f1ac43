"""``labd serve``: the daemon, as a control process and an API process; ``labd estop``.

``labd estop`` needs no web server: it speaks to the control process's own socket.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from pathlib import Path
from typing import Any

from labd.core import ConfigError


def register(subparsers: Any) -> None:
    """Add the ``serve`` and ``estop`` sub-commands."""
    serve = subparsers.add_parser(
        "serve", help="run the control daemon (REST, WebSocket, dashboard, 3D view)")
    serve.add_argument("--profile", default="sim",
                       help="hardware profile name or TOML path (default: sim)")
    serve.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    serve.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000)")
    serve.add_argument("--no-viz", action="store_true", help="do not start the 3D view")
    serve.add_argument("--viz-port", type=int, default=None,
                       help="3D view port (default LABD_VIZ_PORT or a free one)")
    serve.add_argument("--estop-port", type=int, default=None,
                       help="the control process's own e-stop port, POST /api/estop there "
                       "whatever load the API port is under (default LABD_ESTOP_PORT or a "
                       "free one; shown in the banner and in GET /api/status)")
    serve.add_argument("--no-realtime", action="store_true",
                       help="leave the loop's thread at normal priority and memory unlocked "
                       "(by default labd asks for SCHED_FIFO and mlockall, and says if refused)")
    serve.add_argument("--cpu-wakeup-latency-us", type=int, default=None, metavar="N",
                       help="while the loop runs, no CPU idles in a state slower to leave than "
                       "N us (/dev/cpu_dma_latency, as cyclictest holds it; 0 = idle CPUs poll: "
                       "a tick's tail latency drops, an idle core's power is spent). Default: "
                       "leave the machine's idle states alone")
    serve.set_defaults(handler=_serve)

    estop = subparsers.add_parser(
        "estop", help="e-stop: vent now and latch (no token); prints the new state",
        description="Vents the chambers and latches ESTOP. By default straight through the "
        "control process's socket (no HTTP: works when the web side is wedged or gone); with "
        "--url (or $LABD_URL) through the daemon's HTTP API, from any machine that reaches "
        "it. Reset from the dashboard or POST /api/estop/reset.")
    estop.add_argument("--data-dir", type=Path, default=None,
                       help="the daemon's data folder (default LABD_DATA_DIR or ./data)")
    estop.add_argument("--url", default=None, help="e-stop over HTTP at this daemon instead")
    estop.add_argument("--token", default=None, help="ignored: the e-stop needs none")
    estop.set_defaults(handler=_estop, remote="estop")


def _serve(args: argparse.Namespace) -> int:
    from labd.daemon import Settings
    from labd.daemon.supervisor import supervise

    try:
        settings = Settings.from_environment(profile=args.profile, host=args.host,
                                             port=args.port, viz=not args.no_viz,
                                             viz_port=args.viz_port,
                                             estop_port=args.estop_port,
                                             realtime=not args.no_realtime,
                                             cpu_wakeup_latency_us=args.cpu_wakeup_latency_us)
        from labd.profiles import load_profile

        load_profile(settings.profile)
    except ConfigError as exc:
        print(f"labd serve: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(supervise(settings, settings.profile))


def _estop(args: argparse.Namespace) -> int:
    if args.url or os.environ.get("LABD_URL"):
        from labd.cli._remote import remote_estop

        return remote_estop(args.url or os.environ["LABD_URL"])
    from labd.daemon.channel import control_socket_path, send_estop

    data_dir = args.data_dir or Path(os.environ.get("LABD_DATA_DIR", "") or Path.cwd() / "data")
    path = control_socket_path(data_dir)
    started = time.perf_counter()
    try:
        reply = send_estop(path, client=f"labd estop (pid {os.getpid()})")
    except OSError as exc:
        print(f"labd estop: no labd control process answers on {path} ({exc}); "
              "is labd serve running with this data folder?", file=sys.stderr)
        return 1
    if not reply.get("ok"):
        print(f"labd estop: refused: {reply.get('error')}", file=sys.stderr)
        return 1
    elapsed_ms = 1e3 * (time.perf_counter() - started)
    print(f"labd estop: {reply['result']['state']} ({elapsed_ms:.1f} ms)")
    return 0
