"""Where tests put the screenshots they take: the README's figures only when asked.

``LABD_SCREENSHOTS=docs/figures ./scripts/test tests/browser tests/viz`` refreshes the README's
figures; otherwise they go to a temporary folder, so a test run leaves the checkout clean.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def screenshot_dir() -> Path:
    """The folder for this run's screenshots (created)."""
    folder = Path(os.environ.get("LABD_SCREENSHOTS") or Path(tempfile.gettempdir())
                  / "labd-screenshots")
    folder.mkdir(parents=True, exist_ok=True)
    return folder
