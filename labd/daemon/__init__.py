"""The daemon: ``labd serve``'s supervisor and its two processes, and the channel between them.

- ``labd.daemon.supervisor``: starts the control process, then the API process, restarts them;
- ``labd.daemon.control``: the control process (the loop, the state machine, the rig);
- ``labd.daemon.api``: the API process (HTTP, WebSocket, the dashboard, the 3D view);
- ``labd.daemon.channel``: the typed messages between them, over a Unix socket;
- ``labd.daemon.testing``: both processes' sides in one process, for tests and scripts.

This package imports neither process: each imports only its own side (ARCHITECTURE.md).
"""

from labd.core import is_loopback
from labd.daemon._settings import Settings
from labd.runs import Snapshot, State

__all__ = ["Settings", "Snapshot", "State", "is_loopback"]
