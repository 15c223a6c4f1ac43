"""Shared by every test folder: tests/support (the `labd serve` subprocess helper) importable.

Every daemon a test starts leaves its runtime file (where `labd estop` and the client commands
find it) in a folder of this test session, never in the user's own: a `labd estop` run by a
test vents only the daemons of its session, and the user's commands never see a test's daemon.
"""

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent / "support"))
_RUNTIME = tempfile.mkdtemp(prefix="labd-test-runtime-")
os.environ["LABD_RUNTIME_DIR"] = _RUNTIME
atexit.register(shutil.rmtree, _RUNTIME, ignore_errors=True)
