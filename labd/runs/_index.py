"""The run index: ``<data_dir>/runs/index.jsonl``, one JSON line per change of a run.

The recorder (control process) appends a line when a run starts and when it ends; the API
process lists runs from it, a page at a time, reading only the bytes appended since its last
look. Nobody walks the run folders per request (a lab has thousands of runs; walking 1000 of
them took 240-320 ms). The last line of an id wins. Each line is written with one ``write``
on an ``O_APPEND`` descriptor, so a reader sees whole lines (it ignores an unterminated tail).

At start the control process reconciles the index with the folders (one ``listdir``): runs
the index lacks are read once and added, and runs it lists as ``recording`` that have no
``exit.json`` are marked ``interrupted`` (the daemon that recorded them is gone).
"""

from __future__ import annotations

import bisect
import json
import os
import re
import threading
from pathlib import Path
from typing import Any

__all__ = ["INDEX_NAME", "RunIndexReader", "append_to_index", "entry_of", "reconcile_index"]

INDEX_NAME = "index.jsonl"
_ID = re.compile(r"^\d{8}T\d{6}Z-[0-9a-f]{4}$")


def entry_of(info: Any) -> dict[str, Any]:
    """The index line of a ``RunInfo`` (the folder's path left out)."""
    entry: dict[str, Any] = info.to_json()
    return entry


def append_to_index(runs_dir: Path, entry: dict[str, Any]) -> None:
    """Append one entry; an index that cannot be written is rebuilt at the next start."""
    line = (json.dumps(entry, allow_nan=False, default=str) + "\n").encode()
    fd = os.open(runs_dir / INDEX_NAME, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def _load(path: Path) -> dict[str, dict[str, Any]]:
    entries: dict[str, dict[str, Any]] = {}
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return entries
    for line in data.split(b"\n")[:-1]:  # an unterminated tail is a write in progress
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if isinstance(entry, dict) and isinstance(entry.get("id"), str):
            entries[entry["id"]] = entry
    return entries


def reconcile_index(runs_dir: Path, read_run: Any) -> int:
    """Bring the index up to date with the folders; returns how many entries were added.

    ``read_run(path)`` reads one folder into a ``RunInfo`` (raising ``LookupError`` for one
    that is not a readable run). Call once at start, before any run is recorded.
    """
    if not runs_dir.is_dir():
        return 0
    entries = _load(runs_dir / INDEX_NAME)
    added = 0
    for name in sorted(os.listdir(runs_dir)):
        if not _ID.match(name):
            continue
        known = entries.get(name)
        if known is not None and known.get("status") != "recording":
            continue
        try:
            info = read_run(runs_dir / name)
        except LookupError:
            continue
        append_to_index(runs_dir, entry_of(info))
        added += 1
    return added


class RunIndexReader:
    """The API process's view of the index: every run's latest entry, sorted, newest first.

    :meth:`refresh` reads what was appended since the last call (file I/O: call it off the
    event loop's thread); :meth:`page` answers a listing from memory.
    """

    def __init__(self, runs_dir: Path) -> None:
        self.path = runs_dir / INDEX_NAME
        self._entries: dict[str, dict[str, Any]] = {}
        self._order: list[tuple[str, str]] = []  # (started_at, id), oldest first
        self._offset = 0
        self._inode: int | None = None
        self._lock = threading.Lock()

    def refresh(self) -> None:
        """Take in the lines appended since the last refresh (all of them after a rewrite)."""
        with self._lock:
            try:
                stat = self.path.stat()
            except FileNotFoundError:
                self._reset()
                return
            if stat.st_ino != self._inode or stat.st_size < self._offset:
                self._reset()
                self._inode = stat.st_ino
            if stat.st_size == self._offset:
                return
            with self.path.open("rb") as handle:
                handle.seek(self._offset)
                data = handle.read(stat.st_size - self._offset)
            end = data.rfind(b"\n") + 1
            self._offset += end
            for line in data[:end].split(b"\n")[:-1]:
                try:
                    entry = json.loads(line)
                except ValueError:
                    continue
                if isinstance(entry, dict) and isinstance(entry.get("id"), str):
                    self._put(entry)

    def _reset(self) -> None:
        self._entries.clear()
        self._order.clear()
        self._offset = 0
        self._inode = None

    def _put(self, entry: dict[str, Any]) -> None:
        run_id = entry["id"]
        old = self._entries.get(run_id)
        if old is not None:
            key = (str(old.get("started_at", "")), run_id)
            index = bisect.bisect_left(self._order, key)
            if index < len(self._order) and self._order[index] == key:
                del self._order[index]
        self._entries[run_id] = entry
        bisect.insort(self._order, (str(entry.get("started_at", "")), run_id))

    def __len__(self) -> int:
        return len(self._order)

    def get(self, run_id: str) -> dict[str, Any] | None:
        """The latest entry of one run, or ``None``."""
        return self._entries.get(run_id)

    def page(self, limit: int, before: str | None = None) -> tuple[list[dict[str, Any]], bool]:
        """Up to ``limit`` entries, newest first, older than run ``before`` if given.

        Returns the entries and whether older ones remain. An unknown ``before`` raises
        ``KeyError``.
        """
        with self._lock:
            end = len(self._order)
            if before is not None:
                old = self._entries[before]
                end = bisect.bisect_left(self._order, (str(old.get("started_at", "")), before))
            start = max(0, end - limit)
            chosen = [self._entries[run_id] for _, run_id in reversed(self._order[start:end])]
            return chosen, start > 0
