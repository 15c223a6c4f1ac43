"""One daemon per data folder: an exclusive ``flock`` on the folder, and a note naming the holder.

Two daemons writing one ``runs/`` folder would each list the other's live run as interrupted
and could interleave ids. The lock is taken on the folder itself (a directory can be locked
even when it is read-only); the holder's pid and command line go to ``labd.lock`` beside the
runs, so that the daemon refused can say who has the folder. The kernel drops the lock when
the holder exits, however it exits (SIGKILL included): a stale ``labd.lock`` never blocks.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from labd.core import LabdError

HOLDER_FILE = "labd.lock"


class DataDirLocked(LabdError, RuntimeError):
    """Another process holds the data folder; ``holder`` says who, as far as it is known."""

    def __init__(self, data_dir: Path, holder: str) -> None:
        super().__init__(
            f"data folder {data_dir} is in use by {holder}; stop that daemon or give this one "
            "another folder (LABD_DATA_DIR)")
        self.data_dir = data_dir
        self.holder = holder


class DataDirLock:
    """The held lock on one data folder; :meth:`release` (or process exit) frees it."""

    def __init__(self, data_dir: Path, fd: int, holder_written: bool) -> None:
        self.data_dir = data_dir
        self._fd: int | None = fd
        #: Whether ``labd.lock`` names this process (not on a read-only folder).
        self.holder_written = holder_written

    @classmethod
    def acquire(cls, data_dir: Path) -> DataDirLock:
        """Lock ``data_dir`` (created if missing) or raise :class:`DataDirLocked`.

        ``OSError`` if the folder cannot be created or opened at all.
        """
        data_dir = Path(data_dir)
        data_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(data_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DataDirLocked(data_dir, describe_holder(data_dir)) from None
        except BaseException:
            os.close(fd)
            raise
        return cls(data_dir, fd, _write_holder(data_dir))

    def release(self) -> None:
        """Drop the lock and the holder note; idempotent."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if self.holder_written:
            with contextlib.suppress(OSError):
                (self.data_dir / HOLDER_FILE).unlink()
        os.close(fd)  # closing the descriptor releases the flock

    @property
    def held(self) -> bool:
        """Whether this object still holds the lock."""
        return self._fd is not None


def _write_holder(data_dir: Path) -> bool:
    note = {
        "pid": os.getpid(),
        "command": " ".join([sys.executable, *sys.argv]),
        "started_at": datetime.now(UTC).isoformat(),
    }
    try:
        (data_dir / HOLDER_FILE).write_text(json.dumps(note) + "\n")
    except OSError:  # a read-only folder: still locked, the holder just goes unnamed
        return False
    return True


def describe_holder(data_dir: Path) -> str:
    """Who holds ``data_dir``'s lock, in words (pid and command line when known)."""
    try:
        note: dict[str, Any] = json.loads((Path(data_dir) / HOLDER_FILE).read_text())
        pid = int(note["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return "another process (it left no labd.lock note: a read-only folder?)"
    command = str(note.get("command", "?"))
    with contextlib.suppress(OSError):
        # The live command line, if the pid is alive: the note may predate a pid reuse.
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
        command = raw.replace(b"\0", b" ").decode(errors="replace").strip() or command
    since = note.get("started_at")
    return f"pid {pid} ({command})" + (f", since {since}" if since else "")
