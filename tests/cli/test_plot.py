"""``labd plot RUN``: PNG panels of a run recorded by RunRecorder; errors in words."""

from __future__ import annotations

import argparse
import math
import struct
from pathlib import Path

import pytest

from labd.cli import _plot
from labd.runs import RunRecorder, Snapshot, State, event_time, render_run_figures


def plot(*args: str) -> int:
    parser = argparse.ArgumentParser(prog="labd")
    _plot.register(parser.add_subparsers(dest="command", required=True))
    parsed = parser.parse_args(["plot", *args])
    code: int = parsed.handler(parsed)
    return code


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def record_run(data_dir: Path, *, joints: bool = True, ticks: int = 120) -> str:
    """A step to pi/6 at 1 s, a tip mass at 2 s, a switch to PID at 2.5 s: 3 s at 40 Hz."""
    recorder = RunRecorder(data_dir)
    run_id = recorder.start({"profile": "sim", "simulated": joints,
                             "controller": {"kind": "compact", "gains": {"alpha": 10.0}}},
                            note="plot test").id
    for k in range(ticks):
        t = 10.0 + k / 40  # daemon time: the run starts 10 s after the daemon
        theta_d = math.pi / 6 if t >= 11.0 else 0.0
        theta = theta_d * (1 - math.exp(-3 * max(0.0, t - 11.0)))
        pid = t >= 12.5
        if k == 40:
            recorder.event("setpoint", {"theta_rad": theta_d}, "test")
        if k == 40 + 20:
            recorder.event("disturbance", {"kind": "tip_force", "value": -0.03, "onset_s": 0.5})
        if k == 100:
            recorder.event("controller", {"kind": "pid"}, "test")
        recorder.record(Snapshot(
            t=t, tick=400 + k, state=State.RUNNING, theta=theta, theta_d=theta_d,
            theta_dot=0.0, phi=0.0, phi_d=0.0, u=1e-3 * theta,
            u_terms=({"proportional": 1e-3, "derivative": 0.0, "integral": 2e-4} if pid
                     else {"u_es": 1e-3 * theta, "u_di": 0.0, "u_tilde": 0.0}),
            pressures_bar=(0.0, theta, theta), voltages_v=(0.0, theta, theta),
            estimate=2e-4 if pid else -1e-5, estimate_kind="integral" if pid else "mean",
            controller="pid" if pid else "compact",
            q=tuple(theta / 3 for _ in range(3)) if joints else None, simulated=joints,
        ))
    recorder.stop()
    return run_id


def test_plots_a_run_by_id_into_its_figures_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_id = record_run(tmp_path)
    assert plot(run_id, "--data-dir", str(tmp_path)) == 0
    out = tmp_path / "runs" / run_id / "figures" / "panels.png"
    assert capsys.readouterr().out.strip() == str(out)
    width, height = png_size(out)
    assert width > 400 and height > width  # stacked panels


def test_plots_a_run_folder_by_path_into_out(tmp_path: Path) -> None:
    run_id = record_run(tmp_path / "data")
    assert plot(str(tmp_path / "data" / "runs" / run_id), "--out", str(tmp_path / "figs")) == 0
    png_size(tmp_path / "figs" / "panels.png")
    assert not (tmp_path / "data" / "runs" / run_id / "figures").exists()


def test_the_data_folder_defaults_to_labd_data_dir(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_id = record_run(tmp_path)
    monkeypatch.setenv("LABD_DATA_DIR", str(tmp_path))
    assert plot(run_id) == 0


def test_a_bench_run_without_joint_angles_has_one_panel_less(tmp_path: Path) -> None:
    (sim,) = render_run_figures(tmp_path / "a" / "runs" / record_run(tmp_path / "a"))
    bench_id = record_run(tmp_path / "b", joints=False)
    (bench,) = render_run_figures(tmp_path / "b" / "runs" / bench_id)
    assert sim.name == bench.name == "panels.png"
    assert png_size(bench)[1] < png_size(sim)[1]


def test_events_are_placed_where_they_act() -> None:
    t0 = 10.0
    assert event_time({"t": 11.0, "kind": "setpoint"}, t0) == pytest.approx(1.0)
    disturbance = {"t": 11.5, "kind": "disturbance", "detail": {"onset_s": 0.5}}
    assert event_time(disturbance, t0) == pytest.approx(2.0)
    assert event_time({"t": None, "kind": "arm"}, t0) is None


@pytest.mark.parametrize(
    ("run", "message"),
    [("20261213T152233Z-3f2a", "no run '20261213T152233Z-3f2a' in"),
     ("../no/such/run", "no run folder ../no/such/run"),
     ("not-a-run", "no run 'not-a-run' in")],
)
def test_a_missing_run_is_reported_in_words(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run: str, message: str
) -> None:
    assert plot(run, "--data-dir", str(tmp_path)) == 2
    err = capsys.readouterr().err
    assert err.startswith("labd plot: ") and message in err and "Traceback" not in err


def test_an_empty_run_is_reported_in_words(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_id = record_run(tmp_path, ticks=0)
    assert plot(run_id, "--data-dir", str(tmp_path)) == 2
    assert f"labd plot: run {run_id} has no samples" in capsys.readouterr().err


def test_a_folder_that_is_no_run_is_reported_in_words(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert plot(str(tmp_path)) == 2
    assert "not a run folder (no samples.csv)" in capsys.readouterr().err
