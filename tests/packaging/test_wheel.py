"""A non-editable wheel, installed outside the checkout, has the dashboard, profiles and scenarios.

The wheel is built offline from a copy of the checkout (``--no-build-isolation`` with the
venv's setuptools) and installed ``--no-deps`` into a fresh venv in a temporary folder; the
dependencies come from this venv's site-packages through a ``.pth`` line (which, unlike a
site folder, does not run this venv's editable-install hook, so labd can only come from the
wheel).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import sysconfig
import time
import zipfile
from pathlib import Path

import httpx
import pytest
from conftest import ROOT, copy_checkout

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with only the wheel of labd installed; returns its bin folder."""
    base = tmp_path_factory.mktemp("wheel")
    source = copy_checkout(base / "source")
    dist = base / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                    "--no-build-isolation", "--no-index", "-w", str(dist), str(source)],
                   check=True, capture_output=True, timeout=180)
    (wheel,) = dist.glob("labd-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    assert "labd/_data/web/index.html" in names and "labd/_data/web/js/app.js" in names
    assert "labd/_data/hardware_profiles/sim.toml" in names
    assert "labd/_data/scenarios/paper/fig3b_pid_ki20.toml" in names
    assert "labd/_data/scenarios/experiments/fig10_pid_ki20.toml" in names
    assert "labd/_data/foxglove_layouts/labd.json" in names

    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True).stdout.strip())
    (site / "labd_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
                    str(wheel)], check=True, capture_output=True, timeout=120)
    # The simulator's kernel compiles once per install (numba caches it beside the installed
    # source), as scripts/setup does for a checkout: 25 s here, longer than a daemon's start
    # may take when the machine is loaded.
    subprocess.run([str(python), "-c", "from labd.plant import kernel; kernel.warm()"],
                   check=True, capture_output=True, timeout=240)
    return venv / "bin"


def _environment(tmp: Path) -> dict[str, str]:
    # The runtime folder stays the test session's (tests/conftest.py): the installed daemon's
    # runtime file must not land in the user's own.
    env = {k: v for k, v in os.environ.items()
           if (not k.startswith("LABD_") or k == "LABD_RUNTIME_DIR")
           and k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return {**env, "LABD_DATA_DIR": str(tmp / "data"), "HOME": str(tmp)}


def test_the_wheel_finds_its_data_through_importlib_resources(
    installed: Path, tmp_path: Path
) -> None:
    probe = """
import json, labd
from labd.core import shipped_data_dir
from labd.profiles import available_profiles, load_profile
from labd.scenarios import load_scenario, paper_scenarios_dir
from labd.experiments import experiments_dir, load_experiment
from labd.core import build_info
print(json.dumps({
    "build": build_info(),
    "labd": labd.__file__,
    "web": sorted(p.name for p in shipped_data_dir("web").iterdir()),
    "profiles": available_profiles(),
    "sim_moment": load_profile("sim").actuation.moment_per_bar_n_m,
    "scenarios": sorted(load_scenario(p).figure for p in paper_scenarios_dir().glob("*.toml")),
    "experiments": sorted(load_experiment(p).figure for p in experiments_dir().glob("*.toml")),
}))
"""
    result = subprocess.run([str(installed / "python"), "-c", probe], cwd=tmp_path,
                            env=_environment(tmp_path), capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    found = json.loads(result.stdout)
    assert Path(found["labd"]).is_relative_to(installed.parent)
    # Outside a checkout, and with no LABD_COMMIT given, the commit is not guessed.
    assert found["build"] == {"version": "0.1.0", "commit": "unknown"}
    assert not Path(found["labd"]).is_relative_to(ROOT)
    assert {"index.html", "style.css", "js"} <= set(found["web"])
    assert {"sim", "emulated", "garriga2018"} <= set(found["profiles"])
    assert found["sim_moment"] > 0
    assert len(found["scenarios"]) == len(list((ROOT / "scenarios" / "paper").glob("*.toml")))
    assert "Fig. 3b" in found["scenarios"]
    assert "Fig. 10" in found["experiments"]


def test_the_installed_daemon_serves_the_dashboard(installed: Path, tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [str(installed / "labd"), "serve", "--no-viz", "--no-realtime", "--port", str(port)],
            cwd=tmp_path, env=_environment(tmp_path), stdout=out, stderr=subprocess.STDOUT)
    try:
        # A fresh install's first start (every module imported for the first time, in two
        # processes) took 45 s on a loaded 2-core machine, the next 11 s.
        deadline = time.monotonic() + 120
        page = None
        while page is None:
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline, log.read_text()
            try:
                page = httpx.get(f"http://127.0.0.1:{port}/", timeout=1.0)
            except httpx.TransportError:
                time.sleep(0.1)
        assert page.status_code == 200 and "E-STOP" in page.text.upper()
        script = httpx.get(f"http://127.0.0.1:{port}/js/app.js", timeout=5.0)
        assert script.status_code == 200 and "import" in script.text
        status = httpx.get(f"http://127.0.0.1:{port}/api/status", timeout=5.0).json()
        assert status["profile"] == "sim"
    finally:
        proc.terminate()
        proc.wait(timeout=15)
