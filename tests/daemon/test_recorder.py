"""Run records: folder layout, CSV round trip, events, exit status, and a SIGKILL mid-run."""

from __future__ import annotations

import csv
import io
import json
import math
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

import labd.runs._recorder as recorder_module
from labd import __version__
from labd.runs import (
    RecordingError,
    RunNotFound,
    RunRecorder,
    Snapshot,
    State,
    read_events,
    read_samples,
)


def snapshot(tick: int, **changes: Any) -> Snapshot:
    fields: dict[str, Any] = dict(
        t=0.025 * tick, tick=tick, state=State.RUNNING, theta=0.1 + 1e-3 * tick, theta_d=0.5236,
        theta_dot=0.01, phi=0.0, phi_d=0.0, u=0.002,
        u_terms={"u_es": 0.003, "u_di": -0.0005, "u_tilde": -0.0005},
        pressures_bar=(0.0, 1.2, 1.25), voltages_v=(0.0, 1.3, 1.35), estimate=-1e-4,
        estimate_kind="mean", controller="compact", q=(0.03, 0.033, 0.04),
    )
    fields.update(changes)
    return Snapshot(**fields)


def recorder_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("labd-recorder")]


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    yield
    assert recorder_threads() == []


@pytest.fixture
def recorder(tmp_path: Path) -> Iterator[RunRecorder]:
    rec = RunRecorder(tmp_path)
    yield rec
    rec.close()


def test_a_run_folder_holds_metadata_samples_events_and_exit(recorder: RunRecorder) -> None:
    info = recorder.start(
        {"profile": "sim", "simulated": True, "controller": {"kind": "compact", "gains": {}}},
        note="first try", user_metadata={"operator": "ab"},
    )
    assert info.status == "recording" and recorder.current is not None
    sent = [snapshot(k) for k in range(5)]
    for s in sent:
        recorder.record(s)
    recorder.event("setpoint", {"theta_rad": 0.5236}, client="script (127.0.0.1:5000)")
    done = recorder.stop()

    assert recorder.current is None
    assert (done.status, done.rows_written, done.rows_dropped) == ("stopped", 5, 0)
    assert set(done.files) == {"metadata.json", "samples.csv", "events.jsonl", "exit.json"}
    metadata = json.loads((done.path / "metadata.json").read_text())
    assert metadata["id"] == info.id and metadata["labd_version"] == __version__
    assert metadata["profile"] == "sim" and metadata["simulated"] is True
    assert metadata["note"] == "first try" and metadata["user"] == {"operator": "ab"}
    assert datetime.fromisoformat(metadata["started_at"]).tzinfo is not None

    header, rows = read_samples(done.path)
    assert header[:4] == ["t", "tick", "state", "theta"]
    assert {"pressures_bar.0", "pressures_bar.2", "voltages_v.1", "u_terms.u_es",
            "u_terms.integral", "q1", "q3"} <= set(header)
    assert "q4" not in header
    assert len(rows) == 5
    for row, s in zip(rows, sent, strict=True):
        assert float(row["theta"]) == s.theta  # repr round-trips exactly
        assert int(row["tick"]) == s.tick and row["state"] == "RUNNING"
        assert float(row["u_terms.u_di"]) == s.u_terms["u_di"]
        assert row["u_terms.proportional"] == ""  # a term this controller lacks
        assert float(row["q2"]) == s.q[1]  # type: ignore[index]
        assert row["fault"] == "" and row["simulated"] == "1"

    (event,) = read_events(done.path)
    assert event["kind"] == "setpoint" and event["detail"] == {"theta_rad": 0.5236}
    assert event["client"] == "script (127.0.0.1:5000)"
    assert event["t"] == sent[-1].t  # no clock given: the last recorded tick's time
    end = json.loads((done.path / "exit.json").read_text())
    assert end["status"] == "stopped" and end["rows_written"] == 5


def test_nothing_is_recorded_between_runs(recorder: RunRecorder) -> None:
    recorder.record(snapshot(0))
    recorder.event("arm")
    assert recorder.list_runs() == []
    with pytest.raises(RecordingError):
        recorder.stop()


def test_one_run_at_a_time(recorder: RunRecorder) -> None:
    recorder.start({})
    with pytest.raises(RecordingError, match="stop it first"):
        recorder.start({})
    recorder.stop()


def test_metadata_that_is_not_json_is_refused_before_any_folder(recorder: RunRecorder) -> None:
    with pytest.raises(ValueError, match="not JSON"):
        recorder.start({"gain": math.nan})
    assert not recorder.runs_dir.exists() or list(recorder.runs_dir.iterdir()) == []
    assert recorder.current is None


def test_ids_are_unique_and_sort_by_start_time(tmp_path: Path) -> None:
    times = iter([datetime(2026, 12, 13, 15, 22, 33, tzinfo=UTC)] * 16
                 + [datetime(2026, 12, 13, 15, 22, 34, tzinfo=UTC)] * 2)
    rec = RunRecorder(tmp_path, wall_clock=lambda: next(times))
    ids = []
    for _ in range(8):  # eight runs started in the same second
        ids.append(rec.start({}).id)
        rec.stop()
    later = rec.start({}).id
    rec.stop()
    assert len(set(ids)) == 8
    assert all(i.startswith("20261213T152233Z-") for i in ids)
    assert later > max(ids)
    assert rec.list_runs()[0].id == later  # newest first


@pytest.mark.parametrize("bad", ["..", "../etc", "20261213T152233Z-3f2a/..", "/tmp", "", "x"])
def test_run_ids_are_checked_before_touching_the_disk(recorder: RunRecorder, bad: str) -> None:
    with pytest.raises(RunNotFound, match="not a run id"):
        recorder.run_dir(bad)
    with pytest.raises(RunNotFound):
        recorder.get_run(bad)


def test_an_unknown_id_is_not_found(recorder: RunRecorder) -> None:
    with pytest.raises(RunNotFound, match="no run 20261213T152233Z-3f2a"):
        recorder.get_run("20261213T152233Z-3f2a")


def test_a_full_queue_drops_rows_counts_them_and_never_blocks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    entered, release = threading.Event(), threading.Event()
    original = recorder_module._Writer._add_row

    def stalled(self: Any, writer: Any, s: Snapshot) -> int:
        entered.set()
        release.wait()  # the disk is "stuck" until the test has filled the queue
        return original(self, writer, s)

    monkeypatch.setattr(recorder_module._Writer, "_add_row", stalled)
    rec = RunRecorder(tmp_path, queue_size=10)
    rec.start({})
    rec.record(snapshot(0))
    assert entered.wait(5)
    for k in range(1, 31):
        rec.record(snapshot(k))
    current = rec.current
    assert current is not None and current.rows_dropped == 30 - 10
    release.set()
    done = rec.stop()
    assert (done.rows_written, done.rows_dropped) == (11, 20)
    _, rows = read_samples(done.path)
    assert [int(r["tick"]) for r in rows] == list(range(11))


def test_record_and_event_never_raise(recorder: RunRecorder) -> None:
    recorder.start({})
    recorder.record(object())  # type: ignore[arg-type]
    recorder.record(snapshot(0, theta=math.nan, estimate=None, q=None))
    recorder.event("fault", {"reason": "x", "value": math.inf, "odd": object()})
    done = recorder.stop()
    assert (done.rows_written, done.rows_dropped) == (1, 1)
    _, (row,) = read_samples(done.path)
    assert math.isnan(float(row["theta"])) and row["estimate"] == "" and "q1" not in row
    (event,) = read_events(done.path)
    assert event["detail"]["value"] is None and isinstance(event["detail"]["odd"], str)


def test_events_take_the_daemon_clock_when_given(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, clock=lambda: 42.5)
    rec.start({})
    rec.event("arm", client="dashboard")
    rec.event("disturbance", {"kind": "tip_force", "onset_s": 1.0}, t=7.0)
    done = rec.stop("daemon shutdown")
    assert [(e["t"], e["kind"]) for e in read_events(done.path)] == [
        (42.5, "arm"), (7.0, "disturbance")]
    assert done.status == "daemon shutdown"


def test_switching_controllers_keeps_every_row_aligned_with_the_header(
    recorder: RunRecorder,
) -> None:
    recorder.start({})
    recorder.record(snapshot(0))
    pid_terms = {"proportional": 0.1, "derivative": -0.01, "integral": 0.02}
    recorder.record(snapshot(1, controller="pid", u_terms=pid_terms, estimate_kind="integral"))
    done = recorder.stop()
    with (done.path / "samples.csv").open(newline="") as handle:
        lines = list(csv.reader(handle))
    assert {len(line) for line in lines} == {len(lines[0])}
    _, rows = read_samples(done.path)
    assert rows[0]["u_terms.integral"] == "" and float(rows[1]["u_terms.integral"]) == 0.02


def test_a_run_without_samples_still_has_a_header(recorder: RunRecorder) -> None:
    recorder.start({})
    done = recorder.stop()
    header, rows = read_samples(done.path)
    assert header[0] == "t" and rows == [] and done.rows_written == 0


def test_readers_drop_an_unterminated_last_line(tmp_path: Path) -> None:
    (tmp_path / "samples.csv").write_text("t,theta\n0.0,0.1\n0.025,0.1")
    (tmp_path / "events.jsonl").write_text('{"t": 0.0, "kind": "arm"}\n{"t": 0.1, "ki')
    assert read_samples(tmp_path) == (["t", "theta"], [{"t": "0.0", "theta": "0.1"}])
    assert read_events(tmp_path) == [{"t": 0.0, "kind": "arm"}]


def test_a_folder_without_exit_json_is_an_interrupted_run(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path)
    rec.start({})
    for k in range(3):
        rec.record(snapshot(k))
    done = rec.stop()
    (done.path / "exit.json").unlink()
    again = RunRecorder(tmp_path).get_run(done.id)
    assert again.status == "interrupted" and again.rows_written == 3
    assert again.ended_at is None and again.rows_dropped is None


CHILD = """
import sys, time
from pathlib import Path
from labd.runs import RunRecorder, Snapshot, State

rec = RunRecorder(Path(sys.argv[1]))
print(rec.start({"profile": "sim"}).id, flush=True)
period = 1 / 40
deadline = time.monotonic()
k = 0
while True:
    rec.record(Snapshot(t=k * period, tick=k, state=State.RUNNING, theta=0.5, theta_d=0.5,
                        theta_dot=0.0, phi=0.0, phi_d=0.0, u=0.001, u_terms={"u_es": 0.001},
                        q=(0.1, 0.2, 0.2), fault="a, \\"quoted\\"\\nfault"))
    if k % 10 == 0:
        rec.event("setpoint", {"theta_rad": 0.5, "tick": k}, "test")
    print(k, flush=True)
    k += 1
    deadline += period  # the 40 Hz loop being recorded, not synchronisation
    time.sleep(max(0.0, deadline - time.monotonic()))
"""


def test_a_killed_process_leaves_a_readable_record_missing_at_most_a_second(
    tmp_path: Path,
) -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True,
    )
    assert child.stdout is not None
    try:
        run_id = child.stdout.readline().strip()
        printed = -1
        while printed < 60:  # 1.5 s of ticks: several flushes have happened
            line = child.stdout.readline()
            assert line, "the recording process died"
            printed = int(line)
        child.send_signal(signal.SIGKILL)
        assert child.wait(10) == -signal.SIGKILL
        printed = max([printed] + [int(x) for x in child.stdout.read().split()])
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
        child.stdout.close()

    folder = tmp_path / "runs" / run_id
    text = (folder / "samples.csv").read_text()
    assert text.endswith("\n"), "a partial line was left behind"
    lines = list(csv.reader(io.StringIO(text)))
    header, body = lines[0], lines[1:]
    assert all(len(row) == len(header) for row in body)
    ticks = [int(row[header.index("tick")]) for row in body]
    assert ticks == list(range(len(ticks)))
    assert body[0][header.index("fault")] == 'a, "quoted" fault'
    assert printed - ticks[-1] <= 40, f"lost {printed - ticks[-1]} rows (more than 1 s)"

    info = RunRecorder(tmp_path).get_run(run_id)
    assert info.status == "interrupted" and info.rows_written == len(ticks)
    events = read_events(folder)
    assert events and [e["detail"]["tick"] for e in events] == list(range(0, 10 * len(events), 10))
    assert (folder / "events.jsonl").read_text().endswith("\n")


def test_recording_says_whether_a_run_is_open(recorder: RunRecorder) -> None:
    assert not recorder.recording
    recorder.start({})
    assert recorder.recording
    recorder.stop()
    assert not recorder.recording
