"""Which build ran: ``labd --version``, the status and every run's metadata name the git commit.

The commit is checked against git itself, run by the test on this checkout, not against labd's
own lookup.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from served import LABD, Served

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(180)


def _head() -> str:
    return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()


def test_version_names_the_checkouts_commit(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "LABD_COMMIT"}
    # From another folder: the commit is the installed checkout's, not the current directory's.
    shown = subprocess.run([str(LABD), "--version"], cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=60, check=True).stdout.strip()
    assert shown.startswith("labd 0.1.0 (commit ")
    assert shown.removeprefix("labd 0.1.0 (commit ").removesuffix(")").removesuffix("-dirty") \
        == _head()[:12]


def test_status_and_run_metadata_carry_version_and_commit(tmp_path: Path) -> None:
    with Served(tmp_path / "data") as served:
        status = served.status()
        assert status["version"] == "0.1.0"
        assert status["commit"].removesuffix("-dirty") == _head()
        run = served.http.post("/api/runs", json={"note": "which build"})
        assert run.status_code == 201, run.text
        assert served.http.post("/api/runs/current/stop").status_code == 200
        run_id = run.json()["id"]
    metadata = json.loads((tmp_path / "data" / "runs" / run_id / "metadata.json").read_text())
    assert metadata["labd_version"] == "0.1.0"
    assert metadata["labd_commit"] == status["commit"]
