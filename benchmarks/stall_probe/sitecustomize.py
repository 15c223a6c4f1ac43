"""Stall diagnostics for any labd process started with this folder on PYTHONPATH.

    PYTHONPATH=benchmarks/stall_probe .venv/bin/python benchmarks/daemon_load.py --soak

Every Python process of the run (the benchmark, `labd serve`, the emulated bench) appends to
``$LABD_STALL_LOG`` (default /tmp/labd-stalls.log), each line tagged with pid and program:
- ``gc genN X ms``: cyclic collections over 2 ms;
- ``slow callback X ms (cpu, runqueue wait, minflt) <what>``: asyncio callbacks over 10 ms,
  with the thread's CPU time, its run-queue wait (/proc schedstat) and minor faults over the
  callback, and the HTTP or WebSocket path for request tasks;
- in `labd serve` only, ``stuck`` with every thread's stack when the event loop has run no
  callback for 32 ms, and ``watchdog itself late`` when the probe's own 5 ms sleep took 25.

It patches asyncio's Handle._run, so it slows what it measures a little: use it to find a
stall, not to report timing. (Used by the daemon_load soak.)
"""

from __future__ import annotations

import asyncio.events
import gc
import os
import resource
import sys
import threading
import time
import traceback
from typing import Any

_TAG = f"{os.getpid()}:{os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else 'py'}"
_LOG = open(os.environ.get("LABD_STALL_LOG", "/tmp/labd-stalls.log"), "a", buffering=1)  # noqa: SIM115


def _write(text: str) -> None:
    _LOG.write(f"[{_TAG}] {time.monotonic():.3f} {text}\n")


_gc_started = [0.0]


def _on_gc(phase: str, info: dict[str, Any]) -> None:
    if phase == "start":
        _gc_started[0] = time.perf_counter()
        return
    took = 1e3 * (time.perf_counter() - _gc_started[0])
    if took > 2:
        _write(f"gc gen{info['generation']} {took:.1f} ms collected {info['collected']}")


gc.callbacks.append(_on_gc)

_schedstat: dict[int, int] = {}
_last_callback = [time.monotonic()]


def _runqueue_wait_ns() -> int:
    fd = _schedstat.get(threading.get_ident())
    if fd is None:
        fd = os.open(f"/proc/self/task/{threading.get_native_id()}/schedstat", os.O_RDONLY)
        _schedstat[threading.get_ident()] = fd
    return int(os.pread(fd, 100, 0).split()[1])


def _describe(handle: asyncio.events.Handle) -> str:
    callback = handle._callback  # type: ignore[attr-defined]
    owner = getattr(callback, "__self__", callback)
    text = repr(owner)[:120]
    try:
        scope = owner.get_coro().cr_frame.f_locals["self"].scope
        text += f" {scope.get('method')} {scope.get('path')}"
    except Exception:  # not a request task: the repr is all there is
        pass
    return text


_original_run = asyncio.events.Handle._run


def _timed_run(self: asyncio.events.Handle) -> None:
    _last_callback[0] = time.monotonic()
    wall, cpu, wait = time.perf_counter(), time.thread_time(), _runqueue_wait_ns()
    faults = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
    _original_run(self)
    took = 1e3 * (time.perf_counter() - wall)
    if took > 10:
        _write(f"slow callback {took:.1f} ms (cpu {1e3 * (time.thread_time() - cpu):.1f} ms, "
               f"runqueue wait {(_runqueue_wait_ns() - wait) / 1e6:.1f} ms, minflt "
               f"{resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - faults}) "
               f"{_describe(self)}")


asyncio.events.Handle._run = _timed_run  # type: ignore[method-assign]


def _watch_the_loop() -> None:
    main = threading.main_thread().ident
    reported, previous = 0.0, time.monotonic()
    while True:
        time.sleep(0.005)
        now = time.monotonic()
        if now - previous > 0.025:
            _write(f"watchdog itself late: slept {1e3 * (now - previous):.1f} ms")
        previous = now
        last = _last_callback[0]
        if now - last < 0.032 or last == reported:
            continue
        reported = last
        frames = sys._current_frames()
        names = {t.ident: t.name for t in threading.enumerate()}
        stacks = "".join(
            f"  <{names.get(ident, ident)}> "
            + " | ".join(line.strip() for line in traceback.format_stack(frame)[-2:]) + "\n"
            for ident, frame in frames.items() if ident != threading.get_ident())
        _write(f"stuck {1e3 * (now - last):.1f} ms; main thread is {main}:\n{stacks}")


if any(arg == "serve" for arg in sys.argv):
    threading.Thread(target=_watch_the_loop, name="labd-stall-probe", daemon=True).start()
