"""Which build of labd is running: its version and the git commit it was installed from.

A run record names the build that made it, so that a result can be traced to the code. The
commit is read from the checkout the package was imported from (an editable install); outside
a checkout (a wheel, the Docker image) it is ``LABD_COMMIT`` from the environment when the
image or the installer set it, else ``"unknown"``.
"""

from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path

from labd import __version__

UNKNOWN = "unknown"


@functools.cache
def build_commit() -> str:
    """The git commit of this build, with ``-dirty`` if tracked files differ from it."""
    given = os.environ.get("LABD_COMMIT", "").strip()
    if given:
        return given
    package = Path(__file__).resolve().parents[1]
    checkout = package.parent
    if not (checkout / ".git").exists():
        return UNKNOWN
    git = ["git", "-C", str(checkout)]
    try:
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5, check=True).stdout.strip()
        changed = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, timeout=5, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return UNKNOWN
    if not head:
        return UNKNOWN
    return f"{head}-dirty" if changed.strip() else head


def build_info() -> dict[str, str]:
    """``{"version": ..., "commit": ...}``: what status and run metadata report."""
    return {"version": __version__, "commit": build_commit()}


def version_line() -> str:
    """``labd 0.1.0 (commit 1a2b3c4d5e6f)``: what ``labd --version`` prints."""
    commit = build_commit()
    short = commit if commit == UNKNOWN else commit[:12] + ("-dirty" * commit.endswith("-dirty"))
    return f"labd {__version__} (commit {short})"
