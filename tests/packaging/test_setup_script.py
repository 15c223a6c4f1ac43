"""scripts/setup (run by scripts/serve and scripts/test) installs the locks, only when they change.

Exercised on a stand-in project whose locks pin one small real package (six, with the hashes
labd's own test lock holds for it), so that a real venv and a real pip run in seconds: the venv
then holds exactly the lock; once set up, setup returns without pip and works with no package
index at all; a changed lock makes the venv anew; a hash that does not match installs nothing.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import ROOT

pytestmark = pytest.mark.timeout(240)

PYPROJECT = """\
[build-system]
requires = ["setuptools>=64"]
build-backend = "setuptools.build_meta"

[project]
name = "standin"
version = "0.1.0"

[project.optional-dependencies]
viz = ["six"]
test = ["six"]
"""


def _locked(name: str) -> str:
    """``name``'s entry (pin and hash lines) in labd's own test lock."""
    text = (ROOT / "requirements" / "test.txt").read_text()
    found = re.search(rf"^{name}==\S+(?: ;[^\\\n]*)? \\\n(?:    --hash=\S+(?: \\)?\n)+", text,
                      re.MULTILINE)
    assert found, f"{name} is not in requirements/test.txt"
    return found.group(0)


def _run(project: Path, *extras: str, offline: bool = False) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "VIRTUAL_ENV"))}
    if offline:
        # No configuration (its find-links and indexes) and no index: pip can install nothing.
        env |= {"PIP_CONFIG_FILE": os.devnull, "PIP_NO_INDEX": "1"}
    return subprocess.run([str(project / "scripts" / "setup"), *extras], cwd=project, env=env,
                          capture_output=True, text=True, timeout=180)


def _freeze(project: Path) -> set[str]:
    listed = subprocess.run([str(project / ".venv" / "bin" / "python"), "-m", "pip", "freeze",
                             "--all"], capture_output=True, text=True, check=True).stdout
    return {line for line in listed.splitlines()
            if not line.startswith(("-e ", "# Editable", "standin", "pip=="))}


@pytest.fixture
def project(tmp_path: Path) -> Path:
    (tmp_path / "scripts").mkdir()
    shutil.copy2(ROOT / "scripts" / "setup", tmp_path / "scripts" / "setup")
    (tmp_path / "pyproject.toml").write_text(PYPROJECT)
    (tmp_path / "standin").mkdir()
    (tmp_path / "standin" / "__init__.py").write_text("")
    locks = tmp_path / "requirements"
    locks.mkdir()
    # As labd's: the build backend is locked into every route (the project goes on top of it).
    (locks / "headless.txt").write_text(_locked("setuptools"))
    for route in ("viz", "test"):
        (locks / f"{route}.txt").write_text(_locked("setuptools") + _locked("six"))
    return tmp_path


def test_installs_the_lock_once_then_offline_until_a_lock_changes(project: Path) -> None:
    # As a checkout copied with a venv from another machine would be (its python dangling).
    (project / ".venv" / "bin").mkdir(parents=True)
    (project / ".venv" / "bin" / "python").symlink_to("/nonexistent/host/python3")
    first = _run(project, "viz")
    assert first.returncode == 0, first.stderr
    assert "does not run here; rebuilding" in first.stderr
    assert "installing .[viz] into .venv: 2 locked packages from requirements/viz.txt" \
        in first.stderr
    python = project / ".venv" / "bin" / "python"
    assert subprocess.run([str(python), "-c", "import standin, six"], cwd="/").returncode == 0
    pins = {_locked(name).split()[0] for name in ("setuptools", "six")}
    assert _freeze(project) == pins  # the lock, and nothing else
    stamp = project / ".venv" / ".labd-setup"
    recorded = stamp.read_text()

    again = _run(project, "viz", offline=True)
    assert again.returncode == 0, again.stderr
    assert again.stderr == "" and stamp.read_text() == recorded
    assert _run(project, offline=True).returncode == 0  # fewer extras: already there

    leftover = project / ".venv" / "left-over-from-the-old-lock"
    leftover.write_text("")
    lock = project / "requirements" / "viz.txt"
    lock.write_text("# moved by scripts/upgrade-deps\n" + lock.read_text())
    changed = _run(project, "viz", offline=True)
    assert changed.returncode != 0, "a changed lock must reinstall (and fail offline)"
    assert "the locks or the project changed; making .venv anew" in changed.stderr
    assert not stamp.exists()  # so the next start tries again
    assert not leftover.exists()  # the venv was made anew, not installed over


def test_a_changed_pyproject_installs_again(project: Path) -> None:
    assert _run(project).returncode == 0
    (project / "pyproject.toml").write_text(PYPROJECT.replace('version = "0.1.0"',
                                                               'version = "0.2.0"'))
    changed = _run(project, offline=True)
    assert "making .venv anew" in changed.stderr
    assert changed.returncode != 0, "a changed pyproject.toml must reinstall (and fail offline)"
    assert _run(project).returncode == 0


def test_a_hash_that_does_not_match_installs_nothing(project: Path) -> None:
    lock = project / "requirements" / "viz.txt"
    lock.write_text(re.sub(r"sha256:[0-9a-f]{64}", "sha256:" + "0" * 64, lock.read_text()))
    result = _run(project, "viz")
    assert result.returncode != 0
    assert "hash" in result.stderr.lower()
    assert not (project / ".venv" / ".labd-setup").exists()


def test_an_extra_no_lock_holds_is_refused(project: Path) -> None:
    result = _run(project, "bluetooth")
    assert result.returncode == 2
    assert "no lock holds the extras 'bluetooth'" in result.stderr
