"""``labd bringup``: the first-day check on the emulated bench, with the faults it must catch.

The emulated profile runs its bench (plant, board and Aurora emulators) in a child process,
reached over real ptys by labd's drivers. A miswired bench (two tubes swapped) and a bench
whose bending reads the other way (the robot mounted turned half a turn in the tracker's
frame) are copies of that profile; the bench-tier case serves an emulated bench in this
process on ptys named in a bench profile, as a real bench's ports would be.
"""

from __future__ import annotations

import argparse
import io
import json
import re
from pathlib import Path
from typing import Any

import pytest

from labd.cli import _bringup
from labd.emulators import Bench
from labd.profiles import load_profile

EMULATED = Path(__file__).resolve().parents[2] / "hardware_profiles" / "emulated.toml"


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="labd")
    _bringup.register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["bringup", *argv])


def _profile(tmp_path: Path, name: str, edit: tuple[str, str] | None = None) -> Path:
    text = EMULATED.read_text()
    if edit is not None:
        old, new = edit
        assert old in text
        text = text.replace(old, new, 1)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _bringup_on(profile: Path, tmp_path: Path, *extra: str,
                ask: Any = None) -> tuple[int, str, dict[str, Any]]:
    out = io.StringIO()
    report = tmp_path / "report.json"
    code = _bringup.run(_args(str(profile), "--report", str(report), *extra), out=out, ask=ask)
    return code, out.getvalue(), json.loads(report.read_text())


def _statuses(report: dict[str, Any]) -> dict[str, str]:
    return {step["name"]: step["status"] for step in report["steps"]}


def test_the_emulated_bench_passes_every_step(tmp_path: Path) -> None:
    code, out, report = _bringup_on(_profile(tmp_path, "bench_ok"), tmp_path)
    assert code == 0, out
    assert _statuses(report) == dict.fromkeys(
        ["tracker", "sensors", "board", "monitors", "chamber 0", "chamber 1", "chamber 2",
         "watchdog"], "pass")
    lines = [line for line in out.splitlines() if line.startswith("[")]
    assert len(lines) == 8 and all(line.startswith("[PASS]") for line in lines)
    assert "... resetting" not in out and "... chamber 1 at 0.30 bar" in out  # progress
    steps = {step["name"]: step["data"] for step in report["steps"]}
    assert steps["tracker"]["speed_baud"] == 115200 and steps["tracker"]["firmware"]
    assert steps["board"]["reset_reason"] == ["power_on"]
    assert all(abs(b) < 0.05 for b in steps["monitors"]["monitor_bar"])
    for chamber in range(3):
        assert steps[f"chamber {chamber}"]["measured_bar"] == pytest.approx(0.3, abs=0.05)
        assert steps[f"chamber {chamber}"]["bend_rad"] > 0.05
    watchdog = steps["watchdog"]
    assert 0.2 <= watchdog["board_since_last_command_s"] < 0.3


def test_a_miswired_chamber_is_caught_and_named(tmp_path: Path) -> None:
    profile = _profile(tmp_path, "miswired",
                       ("[emulator]\n", "[emulator]\nchamber_of_output = [1, 0, 2]\n"))
    code, out, report = _bringup_on(profile, tmp_path)
    assert code == 1
    statuses = _statuses(report)
    assert (statuses["chamber 0"], statuses["chamber 1"], statuses["chamber 2"]) == (
        "fail", "fail", "pass")
    assert "bending sign" not in statuses  # a tube, not a sign
    line = next(x for x in out.splitlines() if x.startswith("[FAIL] chamber 0"))
    assert re.search(r"1[5-9]\d deg off its direction, as chamber 1 or 2 should", line)
    assert "output 0 feeds the wrong chamber (swap the tubes)" in line


def test_a_swapped_sign_is_caught_as_a_sign(tmp_path: Path) -> None:
    # The robot turned half a turn about its axis in the tracker's frame: a 5-DOF sensor
    # cannot see it at registration, so every bend reads opposite its chamber's direction.
    profile = _profile(tmp_path, "turned", ("base_quat_wxyz = [1.0, 0.0, 0.0, 0.0]",
                                            "base_quat_wxyz = [0.0, 0.0, 0.0, 1.0]"))
    code, out, report = _bringup_on(profile, tmp_path)
    assert code == 1
    statuses = _statuses(report)
    assert [statuses[f"chamber {i}"] for i in range(3)] == ["fail"] * 3
    assert statuses["bending sign"] == "fail"
    assert "registration's x-axis is reversed" in out


@pytest.fixture
def bench_profile(tmp_path: Path) -> Any:
    with Bench.from_profile(load_profile(str(EMULATED))) as bench:
        text = EMULATED.read_text().replace('tier = "emulated"', 'tier = "bench"')
        text = text.replace("[board]", f'[board]\nurl = "{bench.ports.board}"', 1)
        text = text.replace("[tracker]", f'[tracker]\nurl = "{bench.ports.tracker}"', 1)
        path = tmp_path / "real_bench.toml"
        path.write_text(text)
        yield path, bench


def test_a_bench_profile_is_not_pressurised_without_confirmation(
    bench_profile: tuple[Path, Bench], tmp_path: Path
) -> None:
    path, bench = bench_profile
    questions: list[str] = []

    def answer(question: str) -> str:
        questions.append(question)
        return "yes"  # not the word asked for

    code, out, report = _bringup_on(path, tmp_path, ask=answer)
    assert code == 1 and len(questions) == 1 and "Type 'pressurise'" in questions[0]
    statuses = _statuses(report)
    assert statuses["tracker"] == statuses["board"] == statuses["monitors"] == "pass"
    assert [statuses[f"chamber {i}"] for i in range(3)] + [statuses["watchdog"]] == ["skip"] * 4
    assert "rerun with --yes" in out and not report["confirmed"]
    assert bench.board.firmware.counters.watchdog_trips == 0  # never pressurised
    assert max(bench.state.pressures_bar) == 0.0


def test_a_bench_profile_is_pulsed_after_the_typed_confirmation(
    bench_profile: tuple[Path, Bench], tmp_path: Path
) -> None:
    path, bench = bench_profile
    _, out, report = _bringup_on(path, tmp_path, ask=lambda question: "pressurise")
    assert report["confirmed"]
    steps = {step["name"]: step for step in report["steps"]}
    # This bench's plant is planar (in its x-z plane): chamber 0 bends along it and passes;
    # a bench profile expects chambers 1 and 2 at +-60 degrees, which this one cannot show.
    assert steps["chamber 0"]["status"] == "pass", out
    assert steps["chamber 1"]["data"]["measured_bar"] == pytest.approx(0.3, abs=0.05)
    assert steps["watchdog"]["status"] == "pass", out
    assert bench.board.firmware.counters.watchdog_trips == 1


def test_a_sim_profile_is_refused_in_words(capsys: pytest.CaptureFixture[str]) -> None:
    assert _bringup.run(_args("sim")) == 2
    assert "no tracker and board to bring up" in capsys.readouterr().err
