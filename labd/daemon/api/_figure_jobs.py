"""Figures of finished runs, drawn one at a time by ``labd plot`` children at the lowest priority.

Forty recordings stopped in a row once made forty plotting children (4 GB resident). Here a
bounded queue holds the runs waiting (a run already waiting is not queued twice; a full queue
refuses, and ``labd plot RUN`` draws that run by hand), one child draws at a time under
``nice 19``, and each child dies with the API process (``PR_SET_PDEATHSIG``): none is orphaned.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import logging
import os
import signal
import sys
from pathlib import Path

__all__ = ["FigureJobs"]

log = logging.getLogger("labd.api.figures")
_PR_SET_PDEATHSIG = 1


def _child_setup() -> None:  # runs in the child between fork and exec
    os.nice(19)
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


class FigureJobs:
    """``submit(run_dir)`` queues a figure; :meth:`run` draws them in order, one at a time."""

    def __init__(self, max_waiting: int = 8, timeout_s: float = 120.0) -> None:
        self._queue: asyncio.Queue[Path] = asyncio.Queue(max_waiting)
        self._waiting: set[Path] = set()
        self.timeout_s = timeout_s
        self.drawing: Path | None = None
        self.drawn = 0
        self.refused = 0
        self.failed = 0
        self._idle = asyncio.Event()
        self._idle.set()

    def submit(self, run_dir: Path) -> bool:
        """Queue a run's figure; False if the queue is full (nothing else happens)."""
        if run_dir in self._waiting or run_dir == self.drawing:
            return True
        try:
            self._queue.put_nowait(run_dir)
        except asyncio.QueueFull:
            self.refused += 1
            log.warning("figure of %s not queued: %d are waiting (labd plot draws it)",
                        run_dir.name, self._queue.qsize())
            return False
        self._waiting.add(run_dir)
        self._idle.clear()
        return True

    def stats(self) -> dict[str, object]:
        """For the status: what is being drawn and waiting, and the counts."""
        return {"drawing": self.drawing.name if self.drawing else None,
                "waiting": self._queue.qsize(), "drawn": self.drawn, "refused": self.refused,
                "failed": self.failed}

    async def wait_idle(self, timeout_s: float) -> bool:
        """Until nothing is waiting or drawing (shutdown lets figures finish, within reason)."""
        try:
            await asyncio.wait_for(self._idle.wait(), timeout_s)
        except TimeoutError:
            return False
        return True

    async def run(self) -> None:
        """Draw queued figures until cancelled (a child being drawn is killed then)."""
        while True:
            run_dir = await self._queue.get()
            self._waiting.discard(run_dir)
            self.drawing = run_dir
            try:
                await self._draw(run_dir)
            finally:
                self.drawing = None
                if self._queue.empty():
                    self._idle.set()

    async def _draw(self, run_dir: Path) -> None:
        process = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "labd", "plot", str(run_dir),
            stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE, preexec_fn=_child_setup)
        try:
            _, err = await asyncio.wait_for(process.communicate(), self.timeout_s)
        except TimeoutError:
            await _kill(process)
            self.failed += 1
            log.warning("figures of %s took over %g s: given up", run_dir.name, self.timeout_s)
            return
        except BaseException:  # cancelled: never leave the child behind
            await _kill(process)
            raise
        if process.returncode == 0 or b"no samples" in err:
            self.drawn += 1
        else:
            self.failed += 1
            log.warning("figures of %s failed: %s", run_dir.name,
                        err.decode(errors="replace")[-500:])


async def _kill(process: asyncio.subprocess.Process) -> None:
    with contextlib.suppress(ProcessLookupError):
        process.kill()
    await process.wait()
