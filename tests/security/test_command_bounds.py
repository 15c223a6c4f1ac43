"""Input that is accepted must be bounded: a command refuses work it could never finish.

Each case is what a user might type (or a script might generate): a sample period of 0.1 us
over an hour, a sweep of 10^8 or 10^9 variants, a negative seed, a tip force of -1e300 N. Each
gets one line naming the option or the file and key, the number it would make and the limit,
and nothing is written.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from labd.cli import main
from labd.core import DISTURBANCE_LIMITS
from labd.profiles import load_profile
from labd.scenarios import MAX_SAMPLES
from labd.sweep import MAX_VARIANTS

ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "scenarios" / "paper" / "fig2b_pid_ki10.toml"


def _scenario(tmp_path: Path, old: str, new: str) -> Path:
    text = BASE.read_text()
    assert old in text
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err[-2000:]
    return err


def test_simulate_refuses_more_samples_than_a_run_may_record(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = _scenario(tmp_path, "duration_s = 10.0",
                         "duration_s = 3600.0\nsample_period_s = 1e-7")
    out = tmp_path / "out"
    assert main(["simulate", str(scenario), "--out", str(out)]) == 2
    line = _one_line(capsys)
    assert str(scenario) in line and "sample_period_s" in line
    assert "3.6e+10 samples" in line and str(MAX_SAMPLES) in line
    assert not out.exists()


@pytest.mark.parametrize(("arguments", "expected"), [
    (["--set", "controller.Ki=1:2:100000000"], r"COUNT 100000000 is more than the (\d+)"),
    (["--set", "controller.Ki=1:2:100000000000000000000"], r"COUNT \d{21} is more than the (\d+)"),
    (["--set", "controller.Ki=0:1:1000", "--set", "controller.Kp=0:1:1000",
      "--set", "controller.Kv=0:1:1000"], r"would make 1000000000 variants, more than the (\d+)"),
    (["--set", "controller.Ki=1:2", "--random", "100000000"],
     r"100000000 variants is more than the (\d+)"),
])
def test_sweep_refuses_more_variants_than_it_may_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], arguments: list[str],
        expected: str) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", str(BASE), *arguments, "--out", str(out)]) == 2
    found = re.search(expected, _one_line(capsys))
    assert found and int(found.group(1)) == MAX_VARIANTS
    assert not out.exists()


def test_a_negative_seed_names_the_option(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", str(BASE), "--set", "controller.Ki=1:2", "--random", "3",
                 "--seed", "-1", "--out", str(out)]) == 2
    assert "--seed: -1: a seed is a whole number >= 0" in _one_line(capsys)
    assert not out.exists()


@pytest.mark.parametrize(("kind", "value"), [("tip_force", -1e300), ("tip_moment", 1e3),
                                             ("gravity", 1e300)])
def test_a_disturbance_beyond_physics_is_refused_naming_file_and_key(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str, value: float) -> None:
    scenario = _scenario(tmp_path, 'kind = "tip_moment"\nvalue = -1.0',
                         f'kind = "{kind}"\nvalue = {value!r}')
    assert main(["simulate", str(scenario), "--out", str(tmp_path / "out")]) == 2
    line = _one_line(capsys)
    limit, unit = DISTURBANCE_LIMITS[kind]
    assert str(scenario) in line and "disturbance" in line
    assert f"beyond |{limit:g}| {unit}" in line


def test_a_profile_with_gravity_beyond_physics_is_refused(tmp_path: Path) -> None:
    emulated = (ROOT / "hardware_profiles" / "emulated.toml").read_text()
    table = re.search(r"^\[emulator\.disturbance\]\n(?:(?!\[).*\n)*", emulated, re.MULTILINE)
    assert table, "the emulated profile has an [emulator.disturbance] table"
    path = tmp_path / "heavy.toml"
    path.write_text(emulated.replace(
        table.group(0), '[emulator.disturbance]\nkind = "gravity"\nvalue = 1e300\n\n'))
    with pytest.raises(ValueError, match=r"heavy.toml: emulator.disturbance.*beyond \|1000\|"):
        load_profile(path)
