"""Saying so when a step that is usually quick is not: a first compile, a slow device."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TypeVar

__all__ = ["announce_if_slow"]

T = TypeVar("T")


def announce_if_slow(work: Callable[[], T], say: Callable[[str], None], what: str,
                     hint: str = "", *, after_s: float = 3.0, every_s: float = 10.0) -> T:
    """``work()``; if it runs past ``after_s``, ``say`` what it is, then every ``every_s``.

    The lines: ``"{what} ({hint}) ..."``, ``"{what}: 13 s so far"``, ...,
    ``"{what}: done in 41 s"``; nothing at all when ``work`` is quick (a cache loaded).
    """
    done = threading.Event()
    started = time.monotonic()
    spoke = threading.Event()

    def watch() -> None:
        if done.wait(after_s):
            return
        spoke.set()
        say(f"{what} ({hint}) ..." if hint else f"{what} ...")
        while not done.wait(every_s):
            say(f"{what}: {time.monotonic() - started:.0f} s so far")

    watcher = threading.Thread(target=watch, name="labd-progress", daemon=True)
    watcher.start()
    try:
        return work()
    finally:
        done.set()
        watcher.join()
        if spoke.is_set():
            say(f"{what}: done in {time.monotonic() - started:.0f} s")
