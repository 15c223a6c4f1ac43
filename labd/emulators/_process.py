"""The emulated bench in a child process, so that its threads never hold the daemon's GIL.

In the daemon's own process the plant stepping at 200 Hz and the two device threads took a
fifth of a core and, through the GIL, delayed control ticks by more than a period in soaks.
A real bench is another machine; the child process is the closest stand-in.

``python -m labd.emulators`` reads the profile as one JSON line on stdin, starts the bench,
prints its ports as one JSON line (as ``labd emulate`` does) and serves until its stdin closes
(the parent stopped, or died: no orphan keeps the ptys) or SIGTERM / SIGINT.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType

from labd.emulators._bench import Bench, BenchPorts
from labd.profiles import Profile, parse_profile

#: Interpreter start, imports and opening the ptys take about a second on a busy machine.
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0


def serve_bench(profile: Profile, stop: threading.Event, program: str) -> int:
    """Run the profile's bench, print its ports as one JSON line and serve until ``stop``.

    SIGINT and SIGTERM set ``stop`` while it serves (call from the main thread). Returns the
    exit status; problems go to stderr after ``program``.
    """
    try:
        _serve(profile, stop, lambda ports: print(ports.to_json(), flush=True))
    except ValueError as exc:  # no [emulator] or [regulators] table
        print(f"{program}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{program}: cannot open the emulated devices: {exc}", file=sys.stderr)
        return 1
    return 0


def _serve(profile: Profile, stop: threading.Event,
           announce: Callable[[BenchPorts], None]) -> None:
    bench = Bench.from_profile(profile)

    def request_stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with bench:
            announce(bench.ports)
            stop.wait()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def child_main() -> int:
    """``python -m labd.emulators``: the child's side of :class:`BenchProcess`."""
    line = sys.stdin.readline()
    try:
        message = json.loads(line)
        profile = parse_profile(message["profile"], source=message["name"])
    except (ValueError, KeyError, TypeError) as exc:
        print(f"labd emulated bench: bad profile on stdin: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def wait_for_parent() -> None:
        sys.stdin.read()  # returns at end of file: the parent closed the pipe or died
        stop.set()

    threading.Thread(target=wait_for_parent, name="labd-bench-parent", daemon=True).start()

    return serve_bench(profile, stop, "labd emulated bench")


class BenchProcess:
    """An emulated bench for ``profile`` served by a child ``python -m labd.emulators``."""

    def __init__(self, profile: Profile) -> None:
        self.profile = profile
        self._process: asyncio.subprocess.Process | None = None

    async def start(self) -> BenchPorts:
        """Start the child and wait for its ports; raises ``RuntimeError`` if it fails."""
        if self._process is not None:
            raise RuntimeError("the bench process is already running")
        process = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "labd.emulators",
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
            # Its own session: a Ctrl-C meant for the daemon must not take the bench away
            # before the daemon has vented through it.
            start_new_session=True,
        )
        self._process = process
        assert process.stdin is not None and process.stdout is not None
        message = {"name": self.profile.name, "profile": self.profile.model_dump(mode="json")}
        process.stdin.write((json.dumps(message) + "\n").encode())
        try:
            await process.stdin.drain()
            line = await asyncio.wait_for(process.stdout.readline(), START_TIMEOUT_S)
            data = json.loads(line)
            return BenchPorts(tracker=str(data["tracker"]), board=str(data["board"]))
        except (TimeoutError, ValueError, KeyError, TypeError, OSError) as exc:
            await self.stop()
            raise RuntimeError(
                "the emulated bench process did not report its ports"
                f" ({type(exc).__name__}: {exc}); its messages are above") from exc

    async def stop(self) -> None:
        """Close the child's stdin (it stops its emulators and exits); kill it if it hangs."""
        process, self._process = self._process, None
        if process is None:
            return
        if process.stdin is not None:
            process.stdin.close()
        try:
            await asyncio.wait_for(process.wait(), STOP_TIMEOUT_S)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            await process.wait()
