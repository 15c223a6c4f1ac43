"""The skeleton every device emulator shares: a pseudo-terminal served by one thread.

:class:`PtyServer` opens the pty (raw, echo off, before its path is published), keeps its own
slave descriptor open (so reading the master never fails with EIO while a client closes and
reopens the port), and runs one thread that waits on the master and a wake-up pipe, reads
what the client wrote and hands it to :meth:`PtyServer._serve_bytes`. Only that thread opens,
reads and closes the pty; other threads ask it through :meth:`PtyServer._in_server`.
``unplug()`` / ``replug()`` close the pty under a connected client and open a fresh one, as
pulling a USB cable and putting it back does; an optional ``link_path`` symlink follows the
new slave, like ``/dev/serial/by-id/...``.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import termios
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

#: Longest sleep of the server thread with nothing due [s]: it also bounds a missed wake-up.
IDLE_WAIT_S = 1.0


class PtyServer:
    """A device on a pseudo-terminal, served from one thread; subclasses say what it does.

    Subclasses override :meth:`_serve_bytes` (bytes from the client, possibly none: the thread
    also wakes for timers), and may override :meth:`_wait_s` (how long the thread may sleep),
    :meth:`_plugged_in` / :meth:`_unplugging` (a pty opened / about to close) and
    :meth:`_on_start` (before the thread starts). ``initial_baud`` sets the slave's speed
    as the device's USB-serial adapter would open (None: the pty's own).
    """

    thread_name = "labd-pty-server"

    def __init__(self, *, link_path: str | os.PathLike[str] | None = None,
                 initial_baud: int | None = None) -> None:
        self._link = Path(link_path) if link_path is not None else None
        self._initial_baud = initial_baud
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name = ""
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._requests: list[tuple[Callable[[], None], threading.Event]] = []
        self._requests_lock = threading.Lock()

    @property
    def port(self) -> str:
        """The path a client opens: ``link_path`` if given, else the pty slave (or "")."""
        return str(self._link) if self._link is not None else self._slave_name

    @property
    def slave_name(self) -> str:
        """The current ``/dev/pts/N`` (changes on :meth:`replug`)."""
        return self._slave_name

    @property
    def plugged(self) -> bool:
        """False between :meth:`unplug` and :meth:`replug`."""
        return self._master is not None

    def start(self) -> str:
        """Open the pty and start serving; returns :attr:`port`."""
        if self._thread is not None:
            raise RuntimeError(f"{type(self).__name__} is already running")
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._open_pty()
        self._on_start()
        self._thread = threading.Thread(target=self._serve, name=self.thread_name, daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop serving, join the thread and close every descriptor; idempotent."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        self._wake()
        thread.join()
        self._close_pty()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def unplug(self) -> None:
        """Pull the USB cable: the pty disappears and a client sees its port hang up."""
        self._in_server(self._close_pty)

    def replug(self) -> None:
        """Plug the cable back in: a fresh pty (a new slave name; ``link_path`` follows)."""

        def plug_in() -> None:
            if self._master is None:
                self._open_pty()

        self._in_server(plug_in)

    # -- for subclasses ----------------------------------------------------------------------

    def _serve_bytes(self, master: int | None, data: bytes) -> None:
        """Handle ``data`` from the client (empty: a timer wake-up); reply on ``master``.

        ``master`` is None while unplugged: the device's timers still run.
        """
        raise NotImplementedError

    def _wait_s(self) -> float:
        """How long the server thread may sleep before :meth:`_serve_bytes` is due [s]."""
        return IDLE_WAIT_S

    def _plugged_in(self, slave_name: str) -> None:
        """A pty was opened at ``slave_name`` (server thread, or the starting thread)."""

    def _unplugging(self) -> None:
        """The pty is about to close."""

    def _on_start(self) -> None:
        """Called by :meth:`start` once the pty is open, before the thread starts."""

    def _in_server(self, action: Callable[[], None]) -> None:
        """Run ``action`` on the server thread (at once if it is not running) and wait."""
        if self._thread is None:
            action()
            return
        done = threading.Event()
        with self._requests_lock:
            self._requests.append((action, done))
        self._wake()
        if not done.wait(5.0):
            raise RuntimeError(f"{type(self).__name__}'s server thread did not respond")

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _write_all(self, fd: int, data: bytes, limit_s: float = 1.0) -> None:
        """Write all of ``data`` to ``fd``, giving up after ``limit_s`` [s].

        A client that stops reading fills the pty; the device then drops the rest rather
        than stall, and never waits past :meth:`stop`.
        """
        view = memoryview(data)
        deadline = time.monotonic() + limit_s
        while view and not self._stop.is_set() and time.monotonic() < deadline:
            try:
                written = os.write(fd, view)
            except BlockingIOError:
                select.select([], [fd], [], 0.05)
                continue
            view = view[written:]

    # -- internals ---------------------------------------------------------------------------

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # raw and no echo before anyone can open it
        if self._initial_baud is not None:
            attrs = termios.tcgetattr(slave)
            speed = getattr(termios, f"B{self._initial_baud}")
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(slave, termios.TCSANOW, attrs)
        os.set_blocking(master, False)
        name = os.ttyname(slave)
        if self._link is not None:
            with contextlib.suppress(FileNotFoundError):
                self._link.unlink()
            self._link.symlink_to(name)
        self._master, self._slave, self._slave_name = master, slave, name
        self._plugged_in(name)

    def _close_pty(self) -> None:
        if self._master is not None:
            self._unplugging()
        master, slave = self._master, self._slave
        self._master = self._slave = None
        if self._link is not None:
            with contextlib.suppress(FileNotFoundError):
                self._link.unlink()
        # Our slave fd kept master reads from failing (EIO) whenever the client closed its
        # end; closing both hangs the client up.
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)

    def _run_requests(self) -> None:
        with self._requests_lock:
            requests, self._requests = self._requests, []
        for action, done in requests:
            try:
                action()
            finally:
                done.set()

    def _serve(self) -> None:
        while not self._stop.is_set():
            master = self._master
            watched = [self._wake_r] if master is None else [self._wake_r, master]
            readable, _, _ = select.select(watched, [], [], max(0.0, self._wait_s()))
            if self._wake_r in readable:
                os.read(self._wake_r, 64)
                self._run_requests()
            master = self._master
            data = b""
            if master is not None and master in readable:
                try:
                    data = os.read(master, 4096)
                except OSError as exc:
                    if exc.errno not in (errno.EAGAIN, errno.EIO):
                        raise
            self._serve_bytes(master, data)
