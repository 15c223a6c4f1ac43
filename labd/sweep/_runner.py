"""Run a sweep: plan chunks, hand them to local processes or a Dask cluster, keep every row.

Rows are appended to ``DIR/rows.jsonl`` as each chunk finishes, so an interrupted sweep
keeps what it finished and ``--resume`` skips it; ``results.csv`` and ``results.parquet``
are rewritten from that journal at the end (and on Ctrl-C).
"""

from __future__ import annotations

import csv
import importlib
import json
import math
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, TextIO

from labd.core import ConfigError
from labd.sweep._batched import batch_key, batchable
from labd.sweep._ros4 import warm
from labd.sweep._spec import SweepSpec, Variant
from labd.sweep._work import Engine, run_chunk

#: Statuses that count as having run (a diverged variant ran: the plant did diverge).
FINISHED = ("ok", "diverged")
_HEAD = ("index",)
_TAIL = ("paper_conditions", "paper_conditions_hold", "engine", "wall_s", "worker")
#: The most variants one batched chunk takes: beyond it vectorising gains little.
MAX_BATCH = 256


def plan_chunks(variants: list[Variant], engine: Engine, workers: int) -> list[list[Variant]]:
    """Batchable variants grouped by model size into chunks; everything else one by one."""
    if engine != "auto":
        return [[v] for v in variants]
    groups: dict[tuple[object, ...], list[Variant]] = {}
    singles: list[list[Variant]] = []
    for v in variants:
        if batchable(v.scenario):
            groups.setdefault(batch_key(v.scenario), []).append(v)
        else:
            singles.append([v])
    chunks: list[list[Variant]] = []
    for group in groups.values():
        # Two chunks per worker keep every worker busy to the end; more only cost speed.
        size = max(1, min(MAX_BATCH, math.ceil(len(group) / (2 * max(1, workers)))))
        chunks += [group[i : i + size] for i in range(0, len(group), size)]
    return chunks + singles


class ResultStore:
    """``DIR``: the sweep's identity, the journal of rows, the tables."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = Path(out_dir)
        self.journal = self.out_dir / "rows.jsonl"
        self.identity_file = self.out_dir / "sweep.json"

    def open(self, spec: SweepSpec, resume: bool) -> dict[int, dict[str, Any]]:
        """Start or continue; returns the rows already finished (empty unless resuming)."""
        identity = spec.identity()
        if self.identity_file.exists():
            if not resume:
                raise ConfigError(self.out_dir, "", "holds a sweep already: add --resume to "
                                  "continue it, or choose another --out")
            stored = json.loads(self.identity_file.read_text())
            if stored != identity:
                raise ConfigError(self.out_dir, "", "holds a different sweep (base file, "
                                  "--set, --random or --seed differ); cannot resume it")
        elif self.out_dir.exists() and any(self.out_dir.iterdir()):
            raise ConfigError(self.out_dir, "", "exists and is not a sweep folder")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.identity_file.write_text(json.dumps(identity, indent=2) + "\n")
        return {i: r for i, r in self.rows().items() if r.get("status") in FINISHED}

    def rows(self) -> dict[int, dict[str, Any]]:
        """The last row of every variant in the journal."""
        rows: dict[int, dict[str, Any]] = {}
        if not self.journal.exists():
            return rows
        for line in self.journal.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by a kill: that variant runs again
            rows[int(row["index"])] = row
        return rows

    def append(self, rows: list[dict[str, Any]]) -> None:
        """Add finished rows to the journal, on disk before returning."""
        with self.journal.open("a") as handle:
            for row in rows:
                handle.write(json.dumps(_jsonable(row)) + "\n")
            handle.flush()
            os.fsync(handle.fileno())

    def write_tables(self, keys: list[str]) -> list[dict[str, Any]]:
        """``results.csv`` and ``results.parquet``, one row per variant by index."""
        rows = [r for _, r in sorted(self.rows().items())]
        columns = _columns(rows, keys)
        with (self.out_dir / "results.csv").open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(columns)
            for row in rows:
                writer.writerow(["" if row.get(c) is None else row.get(c) for c in columns])
        _write_parquet(rows, columns, self.out_dir / "results.parquet")
        return rows


def _jsonable(row: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in row.items()}


def _columns(rows: list[dict[str, Any]], keys: list[str]) -> list[str]:
    fixed = set(_HEAD) | set(keys) | {"status", "message"} | set(_TAIL)
    metrics: dict[str, None] = {}
    for row in rows:
        for name in row:
            if name not in fixed:
                metrics[name] = None
    return [*_HEAD, *keys, "status", "message", *metrics, *_TAIL]


def _write_parquet(rows: list[dict[str, Any]], columns: list[str], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for name in columns:
        values = [row.get(name) for row in rows]
        try:
            arrays[name] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            arrays[name] = pa.array([None if v is None else str(v) for v in values])
    pq.write_table(pa.table(arrays), path)


class Progress:
    """A progress bar with rate and ETA on stderr; plain lines (once a second) if not a tty."""

    def __init__(self, total: int, done: int, stream: TextIO | None = None) -> None:
        self.total, self.done, self.start_done = total, done, done
        self.stream = stream if stream is not None else sys.stderr
        self.started = time.monotonic()
        self.last_line = -math.inf
        self.tty = self.stream.isatty()

    def advance(self, count: int) -> None:
        """``count`` more variants finished."""
        self.done += count
        self.show(final=False)

    def show(self, final: bool) -> None:
        """Draw the bar (always when ``final``)."""
        now = time.monotonic()
        if not final and not self.tty and now - self.last_line < 1.0 and self.done < self.total:
            return
        self.last_line = now
        elapsed = now - self.started
        ran = self.done - self.start_done
        rate = ran / elapsed if elapsed > 0 else 0.0
        left = self.total - self.done
        eta = _clock(left / rate) if rate > 0 else "--:--"
        width = 24
        filled = int(width * self.done / self.total) if self.total else width
        bar = "#" * filled + "-" * (width - filled)
        percent = 100 * self.done / max(1, self.total)
        line = (f"sweep [{bar}] {self.done}/{self.total} {percent:3.0f}%"
                f"  {rate:.1f} variants/s  elapsed {_clock(elapsed)}  ETA {eta}")
        if self.tty:
            self.stream.write("\r" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _clock(seconds: float) -> str:
    hours, rest = divmod(round(seconds), 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


def _quiet_sigint() -> None:
    # Ctrl-C goes to the whole process group: the parent decides, the workers do not die mid-row.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_local(chunks: list[list[Variant]], workers: int, engine: Engine,
              on_rows: Callable[[list[dict[str, Any]]], None]) -> None:
    """Every chunk in this process (one worker) or a pool of processes."""
    if workers <= 1 or len(chunks) <= 1:
        for chunk in chunks:
            on_rows(run_chunk(chunk, engine))
        return
    if any(batchable(chunk[0].scenario) for chunk in chunks if chunk):
        warm()  # the compiled integrator loaded once, here: the forked workers inherit it
    pool = multiprocessing.get_context("fork").Pool(min(workers, len(chunks)),
                                                     initializer=_quiet_sigint)
    try:
        for rows in pool.imap_unordered(partial(run_chunk, engine=engine), chunks):
            on_rows(rows)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def _distributed() -> Any:
    # Imported when asked for (a local sweep never needs it); only partly typed.
    return importlib.import_module("distributed")


def dask_workers(scheduler: str) -> int:
    """How many threads the cluster's workers have between them."""
    with _distributed().Client(scheduler, timeout="10s") as client:
        return max(1, int(sum(client.nthreads().values())))


def run_dask(chunks: list[list[Variant]], scheduler: str, engine: Engine,
             on_rows: Callable[[list[dict[str, Any]]], None]) -> None:
    """Every chunk as a task on an existing Dask distributed cluster."""
    distributed = _distributed()
    client = distributed.Client(scheduler, timeout="10s")
    futures: list[Any] = []
    try:
        futures = [client.submit(run_chunk, chunk, engine, pure=False) for chunk in chunks]
        by_key = {f.key: chunk for f, chunk in zip(futures, chunks, strict=True)}
        for future in distributed.as_completed(futures):
            try:
                rows = future.result()
            except Exception as exc:  # a lost worker: the chunk's rows say so
                rows = _failed(by_key[future.key], f"{type(exc).__name__}: {exc}")
            on_rows(rows)
    finally:
        if futures:
            client.cancel([f for f in futures if not f.done()])
        client.close()


def _failed(chunk: Iterable[Variant], message: str) -> list[dict[str, Any]]:
    return [{"index": v.index, **v.overrides, "status": "error", "message": message,
             "engine": "", "wall_s": None, "worker": ""} for v in chunk]


@dataclass
class SweepReport:
    """How a sweep ended."""

    total: int
    finished: int
    errors: int
    interrupted: bool
    rows: list[dict[str, Any]]


def run_sweep(spec: SweepSpec, out_dir: Path, *, workers: int | None = None,
              scheduler: str | None = None, resume: bool = False, engine: Engine = "auto",
              progress: TextIO | None = None) -> SweepReport:
    """Validate every variant, run those not finished yet, write the tables."""
    variants = spec.variants()  # everything valid before anything runs or is written
    store = ResultStore(out_dir)
    done = store.open(spec, resume)
    todo = [v for v in variants if v.index not in done]
    if scheduler is not None:
        workers = dask_workers(scheduler)
    elif workers is None:
        workers = os.cpu_count() or 1
    chunks = plan_chunks(todo, engine, workers)
    bar = Progress(len(variants), len(variants) - len(todo), progress)
    bar.show(final=False)

    def keep(rows: list[dict[str, Any]]) -> None:
        store.append(rows)
        bar.advance(len(rows))

    interrupted = False
    try:
        if scheduler is not None:
            run_dask(chunks, scheduler, engine, keep)
        else:
            run_local(chunks, workers, engine, keep)
    except KeyboardInterrupt:
        interrupted = True
    bar.show(final=True)
    rows = store.write_tables([k.key for k in spec.keys])
    finished = sum(1 for r in rows if r.get("status") in FINISHED)
    # A solver that gave up on a state in range is no result either (labd simulate exits 1).
    errors = sum(1 for r in rows if r.get("status") in ("error", "solver_failed"))
    return SweepReport(len(variants), finished, errors, interrupted, rows)
