"""The recorder on a failing disk: a real full tmpfs, a file system gone read-only, a read-only
bind mount, a deleted run folder, and the lock that keeps a second daemon off a data folder.

Mounting needs root (CI runs as root); without it these tests skip and say why.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from labd.runs import (
    DataDirLock,
    DataDirLocked,
    RecordingFailure,
    RecordingUnavailable,
    RunRecorder,
    Snapshot,
    State,
    read_samples,
)

FLUSH_S = 0.05


def snapshot(tick: int) -> Snapshot:
    return Snapshot(
        t=0.025 * tick, tick=tick, state=State.RUNNING, theta=0.1 + 1e-3 * tick, theta_d=0.5,
        theta_dot=0.01, phi=0.0, phi_d=0.0, u=0.002, u_terms={"u_es": 0.003},
        pressures_bar=(0.0, 1.2, 1.25), voltages_v=(0.0, 1.3, 1.35), controller="compact",
        q=(0.03, 0.033, 0.04), fault="x" * 200,  # long rows: the disk fills in a few flushes
    )


def mount(*args: str) -> None:
    result = subprocess.run(["mount", *args], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount ({' '.join(args)}): {result.stderr.strip()} "
                    "(these tests need root)")


def unmount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


@contextlib.contextmanager
def tmpfs(path: Path, size: str) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    mount("-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path))
    try:
        yield path
    finally:
        unmount(path)


def fill(folder: Path) -> Path:
    """Write a file until the file system is full; returns it (delete it to free the space)."""
    filler = folder / "filler"
    with filler.open("wb", buffering=0) as handle:
        with contextlib.suppress(OSError):
            while True:
                handle.write(b"\0" * 4096)
        with contextlib.suppress(OSError):
            while True:
                handle.write(b"\0")
    return filler


class Feeder:
    """Records a row per call, like the loop; collects ``on_failure`` reports."""

    def __init__(self, folder: Path, **kwargs: Any) -> None:
        self.failures: list[RecordingFailure] = []
        self.failed = threading.Event()
        self.threads: set[str] = set()
        self.recorder = RunRecorder(folder, flush_interval_s=FLUSH_S, on_failure=self._failed,
                                    **kwargs)
        self.tick = 0

    def _failed(self, failure: RecordingFailure) -> None:
        self.threads.add(threading.current_thread().name)
        self.failures.append(failure)
        self.failed.set()

    def feed(self, rows: int = 1) -> None:
        for _ in range(rows):
            self.recorder.record(snapshot(self.tick))
            self.tick += 1

    def feed_until(self, condition: Callable[[], bool], timeout_s: float) -> float:
        """Feed a row every 5 ms until ``condition``; returns the seconds it took."""
        started = time.monotonic()
        while not condition():
            assert time.monotonic() - started < timeout_s, "timed out"
            self.feed()
            time.sleep(0.005)  # the loop's pace, not synchronisation
        return time.monotonic() - started


def whole_rows(folder: Path) -> tuple[str, list[list[str]]]:
    text = (folder / "samples.csv").read_text()
    lines = list(csv.reader(io.StringIO(text)))
    return text, lines


def no_stray_files(folder: Path) -> None:
    assert not [p.name for p in folder.iterdir() if p.name.startswith(".")], "a stray .tmp"


def test_a_full_disk_cuts_back_to_the_last_whole_row_and_appends_nothing_more(
    tmp_path: Path,
) -> None:
    with tmpfs(tmp_path / "small", "256k") as disk:
        feeder = Feeder(disk)
        rec = feeder.recorder
        run = rec.start({"profile": "sim"})
        feeder.feed_until(lambda: (rec.current is not None and rec.current.rows_written >= 5), 5)
        filler = fill(disk)
        feeder.feed_until(feeder.failed.is_set, 10)
        (failure,) = feeder.failures
        assert "ENOSPC" in failure.reason and "samples.csv" in failure.reason
        assert feeder.threads == {threading.current_thread().name}  # said in the loop's thread
        folder = rec.runs_dir / run.id
        text, lines = whole_rows(folder)
        assert text.endswith("\n"), "half a row was left at the end"
        assert {len(line) for line in lines} == {len(lines[0])}
        assert len(lines) - 1 == failure.rows_kept == rec.current.rows_written  # type: ignore[union-attr]
        assert rec.current is not None and rec.current.incomplete is not None
        assert rec.health()["problem"] and "no longer being written" in rec.health()["problem"]

        # Space comes back: nothing more is appended to the cut file (no malformed row mid-file).
        filler.unlink()
        size = (folder / "samples.csv").stat().st_size
        feeder.feed(40)
        feeder.feed_until(lambda: rec.current.rows_dropped > 40, 5)  # type: ignore[union-attr]
        assert (folder / "samples.csv").stat().st_size == size

        done = rec.stop()
        assert done.status == "incomplete" and done.incomplete is not None
        assert "ENOSPC" in done.incomplete["reason"] and done.incomplete["at"]
        end = json.loads((folder / "exit.json").read_text())
        assert end["status"] == "incomplete" and end["stopped_by"] == "stopped"
        _, rows = read_samples(folder)
        assert end["rows_written"] == len(rows) == failure.rows_kept
        no_stray_files(folder)
        assert rec.get_run(run.id).status == "incomplete"
        assert rec.last_failure == failure  # still shown after the run stopped


def test_stop_on_a_full_disk_answers_with_the_reason_and_leaves_no_tmp(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "small", "256k") as disk:
        feeder = Feeder(disk)
        rec = feeder.recorder
        run = rec.start({})
        feeder.feed_until(lambda: rec.current.rows_written >= 3, 5)  # type: ignore[union-attr]
        fill(disk)
        feeder.feed_until(feeder.failed.is_set, 10)
        # The disk stays full: the final exit.json cannot be written, stop still answers.
        for leftover in (disk / "runs" / run.id).glob("exit.json"):
            leftover.unlink()  # free what the early exit.json took, then fill that too
        fill(disk / "runs")
        done = rec.stop()
        assert done.status == "incomplete"
        assert done.error is not None and "exit.json not written" in done.error
        assert "ENOSPC" in done.error
        no_stray_files(disk / "runs" / run.id)


def test_a_start_on_a_full_disk_is_refused_with_the_reason_and_leaves_no_folder(
    tmp_path: Path,
) -> None:
    with tmpfs(tmp_path / "small", "64k") as disk:
        (disk / "runs").mkdir()
        fill(disk)
        rec = RunRecorder(disk)
        with pytest.raises(RecordingUnavailable, match="ENOSPC"):
            rec.start({})
        assert list((disk / "runs").iterdir()) == []


@contextlib.contextmanager
def read_only_bind(source: Path, target: Path) -> Iterator[Path]:
    target.mkdir(parents=True, exist_ok=True)
    mount("--bind", str(source), str(target))
    try:
        result = subprocess.run(["mount", "-o", "remount,bind,ro", str(target)],
                                capture_output=True, text=True)
        if result.returncode != 0:
            pytest.skip(f"cannot remount read-only: {result.stderr.strip()}")
        yield target
    finally:
        unmount(target)


def test_a_read_only_data_folder_refuses_a_run_with_the_reason(tmp_path: Path) -> None:
    source = tmp_path / "data"
    (source / "runs").mkdir(parents=True)
    with read_only_bind(source, tmp_path / "ro") as folder:
        rec = RunRecorder(folder, exclusive=True)  # a read-only folder can still be locked
        try:
            health = rec.health()
            assert health["writable"] is False and "not writable" in health["problem"]
            with pytest.raises(RecordingUnavailable, match="EROFS"):
                rec.start({})
            assert rec.current is None and rec.list_runs() == []
            with pytest.raises(DataDirLocked, match="another process"):
                DataDirLock.acquire(folder)  # unnamed holder: it could not write labd.lock
        finally:
            rec.close()


@pytest.fixture
def ext4(tmp_path: Path) -> Iterator[Path]:
    """A small ext4 on a loop device, mounted errors=remount-ro: a disk that can fail."""
    if shutil.which("mkfs.ext4") is None:
        pytest.skip("mkfs.ext4 is not installed (e2fsprogs)")
    image, folder = tmp_path / "disk.img", tmp_path / "ext4"
    with image.open("wb") as handle:
        handle.truncate(4 << 20)
    subprocess.run(["mkfs.ext4", "-q", "-F", str(image)], check=True, capture_output=True)
    folder.mkdir()
    mount("-o", "loop,errors=remount-ro", str(image), str(folder))
    try:
        yield folder
    finally:
        unmount(folder)


def trigger_fs_error(folder: Path) -> None:
    source = subprocess.run(["findmnt", "-n", "-o", "SOURCE", str(folder)],
                            capture_output=True, text=True).stdout.strip()
    trigger = Path("/sys/fs/ext4") / Path(source).name / "trigger_fs_error"
    if not trigger.exists():
        pytest.skip(f"{trigger} does not exist: cannot make the file system fail")
    trigger.write_text("labd test")


def test_a_file_system_gone_read_only_mid_run_is_reported_and_stop_says_why(ext4: Path) -> None:
    feeder = Feeder(ext4)
    rec = feeder.recorder
    run = rec.start({})
    feeder.feed_until(lambda: rec.current.rows_written >= 5, 5)  # type: ignore[union-attr]
    trigger_fs_error(ext4)  # what ext4 does on an I/O error with errors=remount-ro
    feeder.feed_until(feeder.failed.is_set, 5)
    assert "EROFS" in feeder.failures[0].reason
    done = rec.stop()
    assert done.status == "incomplete" and "EROFS" in (done.error or "")
    assert done.rows_written == feeder.failures[0].rows_kept >= 5
    text, lines = whole_rows(ext4 / "runs" / run.id)
    assert text.endswith("\n") and len(lines) - 1 == done.rows_written
    no_stray_files(ext4 / "runs" / run.id)


def test_a_deleted_run_folder_is_noticed_within_a_second(tmp_path: Path) -> None:
    feeder = Feeder(tmp_path)
    rec = feeder.recorder
    run = rec.start({})
    feeder.feed_until(lambda: rec.current.rows_written >= 3, 5)  # type: ignore[union-attr]
    shutil.rmtree(tmp_path / "runs")
    took = feeder.feed_until(feeder.failed.is_set, 5)
    assert took < 1.0, f"noticed after {took:.2f} s"
    assert "deleted" in feeder.failures[0].reason
    assert rec.current is not None and rec.current.incomplete is not None
    done = rec.stop()  # no folder to write exit.json into: an answer, not an exception
    assert done.id == run.id and done.status == "incomplete"
    assert "exit.json not written" in (done.error or "") and done.files == ()


def test_a_replaced_run_folder_is_noticed(tmp_path: Path) -> None:
    feeder = Feeder(tmp_path)
    rec = feeder.recorder
    run = rec.start({})
    folder = rec.runs_dir / run.id
    feeder.feed_until(lambda: rec.current.rows_written >= 1, 5)  # type: ignore[union-attr]
    folder.rename(tmp_path / "moved")
    folder.mkdir()
    feeder.feed_until(feeder.failed.is_set, 5)
    assert "replaced" in feeder.failures[0].reason
    rec.stop()


HOLDER = """
import sys, time
from pathlib import Path
from labd.runs import RunRecorder
rec = RunRecorder(Path(sys.argv[1]), exclusive=True)
print("locked", flush=True)
sys.stdin.read()
rec.close()
"""


def test_a_second_recorder_on_a_locked_folder_is_refused_naming_the_holder_until_it_dies(
    tmp_path: Path,
) -> None:
    with subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path), "--marker"],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) as holder:
        assert holder.stdout is not None and holder.stdin is not None
        try:
            assert holder.stdout.readline().strip() == "locked"
            with pytest.raises(DataDirLocked) as refused:
                RunRecorder(tmp_path, exclusive=True)
            assert f"pid {holder.pid}" in str(refused.value)
            assert "--marker" in str(refused.value)
            RunRecorder(tmp_path).list_runs()  # reading (labd plot, the API) needs no lock
        finally:
            holder.kill()  # SIGKILL: no chance to clean up
            holder.wait(10)
    assert (tmp_path / "labd.lock").exists()  # the note stays; the kernel dropped the lock
    again = RunRecorder(tmp_path, exclusive=True)
    assert json.loads((tmp_path / "labd.lock").read_text())["pid"] == os.getpid()
    again.close()
    assert not (tmp_path / "labd.lock").exists()
    lock = DataDirLock.acquire(tmp_path)  # released on close
    lock.release()
