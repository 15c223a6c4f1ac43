"""The chaos soak: a day of everything going wrong at once, judged by the board's own log.

:class:`Soak` runs ``labd serve`` against the emulated bench of ``chaos_bench.py`` (its own
process: a real bench is another machine), with dashboard-like WebSocket readers, a script
changing setpoints and gains and starting and stopping runs, and an operator who arms again
after every e-stop and fault. Meanwhile it injects faults drawn at random (seeded) from
:data:`KINDS`: the tracker unplugged, frozen or corrupt, the board silent, reset or
unplugged, labd's processes killed or stopped, the disk full, a run's folder deleted, e-stop
storms, law changes mid-run.

The verdict does not come from labd's state. The judge reads the board's journal (written by
the bench beside the board: what it drove, when) against what the soak itself did:

- **pressure only while armed**: every output above 0 V lies in a window that opens when the
  operator asks to arm and closes at the next e-stop, disarm or fault that labd must vent for,
  plus that fault's bound; labd may never pressurise again until the operator arms again;
- **every fault vents**: at each window's close the board's outputs are 0 V;
- **labd comes back**: the board is driven again within :data:`RECOVER_S` of the end of the
  last fault before (the operator arms as soon as labd lets them): a control process that
  never restarts, or a tracker that never reconnects, shows as chambers left vented;
- **e-stops**: each one the soak sends to the e-stop door is answered; its latency is reported
  (the benchmark holds it to 5 ms; the suite makes no timed assertion), timed by a process of
  its own (``estop_probe.py``), with the faults in force when it was sent. One sent while the
  soak holds the control process stopped (SIGSTOP) cannot be answered by any code of labd
  until it resumes: it is counted apart, and the board's watchdog is what must vent then;
- **records**: every run folder's files parse, no CSV row is torn, an incomplete run says why;
- **processes**: after ``labd serve`` is stopped none of its processes is left;
- memory of the control and API processes is sampled and reported.

Every random choice comes from one ``random.Random(seed)``, so ``--seed`` replays a soak's
schedule of faults (the machine's timing still varies).
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import io
import json
import math
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
from served import Served

HERE = Path(__file__).resolve().parent
TICK_S = 0.025
WATCHDOG_S = 0.2  # emulated.toml [board] watchdog_timeout_s
SLACK_S = 0.1  # scheduling slack on a shared machine, on top of every bound
ESTOP_LIMIT_S = 0.005  # the e-stop's answer, held by the benchmark
#: From the end of a fault to pressure again: a control process's restart (the supervisor's
#: back-off, Python's start, the tracker's and the board's set-up), then the operator's arm.
RECOVER_S = 20.0


@dataclass(frozen=True)
class Kind:
    """A fault the soak can inject.

    ``vents``: labd (or the board's watchdog) must vent within ``bound_s`` of the injection;
    a fault that labd may ride out has ``vents=False`` (it may still fault: venting is always
    allowed). ``for_s``: how long a timed fault lasts before the bench undoes it.
    """

    name: str
    vents: bool
    bound_s: float
    for_s: float = 0.0
    weight: float = 1.0


KINDS: tuple[Kind, ...] = (
    # The tracker: a pulled cable is seen at once; a frame 3.5 periods old is stale, and
    # 3 stale ticks in a row fault.
    Kind("tracker_unplug", True, 0.2 + TICK_S, for_s=0.6),
    Kind("tracker_frozen", True, 3.5 * TICK_S + 4 * TICK_S, for_s=0.5),
    Kind("tracker_crc_storm", False, 0.0, for_s=0.5),
    Kind("sensor_missing", False, 0.0, for_s=0.2),
    # The board: silent or unplugged, its watchdog vents; a reset boots vented.
    Kind("board_silent", True, WATCHDOG_S, for_s=0.5),
    Kind("board_unplug", True, WATCHDOG_S, for_s=0.5),
    Kind("board_reset", True, 0.0),
    Kind("board_noise", False, 0.0),
    # labd's processes: a dead API faults the control process; a dead or stopped control
    # process stops feeding the board's watchdog.
    Kind("api_kill", True, 4 * TICK_S, weight=0.4),
    Kind("api_stop", False, 0.0, for_s=1.0, weight=0.5),
    Kind("control_kill", True, WATCHDOG_S, weight=0.4),
    Kind("control_stop", True, WATCHDOG_S, for_s=0.5, weight=0.5),
    # The operator and the script.
    Kind("estop", True, TICK_S, weight=1.5),
    Kind("estop_storm", True, TICK_S),
    Kind("law_change", False, 0.0),
    # The disk.
    Kind("disk_full", False, 0.0, for_s=2.0, weight=0.5),
    Kind("run_folder_deleted", False, 0.0, weight=0.5),
)
BENCH_KINDS = {"tracker_unplug", "tracker_frozen", "tracker_crc_storm", "sensor_missing",
               "board_silent", "board_unplug", "board_reset", "board_noise"}
#: Faults during which labd cannot reach the board: only its watchdog can vent it then.
UNREACHABLE_KINDS = {"board_silent", "board_unplug", "control_stop", "control_kill"}
#: The supervisor gives up after 5 restarts a minute: kills are spaced wider than that.
MIN_S_BETWEEN_KILLS = 15.0
LAWS = ("compact", "energy_shaping", "pid")


class BenchDied(AssertionError):
    """The soak's own bench stopped: nothing after it can be judged."""


class ServeEnded(AssertionError):
    """``labd serve`` itself ended during the soak: a violation, and the end of the soak."""


@dataclass
class Injection:
    kind: str
    wall: float
    vents: bool
    bound_s: float
    detail: str = ""
    for_s: float = 0.0


@dataclass
class Estop:
    """One e-stop the soak sent: when, how long the answer took (None: none), what was on."""

    wall: float
    latency_s: float | None
    during: list[str]
    control_stopped: bool = False


@dataclass
class Window:
    """From the operator's arm request until a fault or e-stop that must vent (+ its bound)."""

    opened: float
    closed: float = math.inf
    closed_by: str = ""


@dataclass
class Violation:
    invariant: str
    wall: float
    detail: str


@dataclass
class Report:
    seed: int
    seconds: float
    injected: dict[str, int] = field(default_factory=dict)
    not_injected: dict[str, str] = field(default_factory=dict)
    violations: list[Violation] = field(default_factory=list)
    estop_latencies_s: list[float] = field(default_factory=list)
    estops_unanswered: int = 0
    estops_without_control: int = 0  # the door closed: the control process was restarting
    estops: list[Estop] = field(default_factory=list)
    telemetry_closes: dict[str, int] = field(default_factory=dict)
    arms: int = 0
    pressurised_s: float = 0.0
    journal_lines: int = 0
    runs_checked: int = 0
    telemetry_messages: int = 0
    telemetry_reconnects: int = 0
    missed_ticks: int = 0
    memory_mb: dict[str, dict[str, float]] = field(default_factory=dict)
    schedule: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        latencies = sorted(self.estop_latencies_s)
        figures: dict[str, Any] = {
            "seed": self.seed, "seconds": self.seconds, "faults_injected": sum(
                self.injected.values()), "violations": len(self.violations),
            "estops": len(latencies), "estops_unanswered": self.estops_unanswered,
            "estops_without_control": self.estops_without_control,
            "arms": self.arms, "pressurised_s": round(self.pressurised_s, 2),
            "runs_checked": self.runs_checked, "telemetry_messages": self.telemetry_messages,
            "telemetry_reconnects": self.telemetry_reconnects, "missed_ticks": self.missed_ticks,
        }
        for name, q in (("p50", 0.5), ("p99", 0.99), ("max", 1.0)):
            if latencies:
                index = min(len(latencies) - 1, math.ceil(q * len(latencies)) - 1)
                figures[f"estop_{name}_ms"] = round(1000 * latencies[max(0, index)], 3)
        stopped = [e for e in self.estops if e.control_stopped]
        figures["estops_control_stopped"] = len(stopped)
        answered = [e.latency_s for e in stopped if e.latency_s is not None]
        if answered:
            figures["estop_control_stopped_max_ms"] = round(1000 * max(answered), 1)
        slow = self.slow_estops()
        figures["estops_slow"] = len(slow)
        during: dict[str, int] = {}
        for estop in slow:
            for kind in estop.during or ["no fault"]:
                during[kind] = during.get(kind, 0) + 1
        figures.update({f"estops_slow_during_{k.replace(' ', '_')}": n
                        for k, n in sorted(during.items())})
        figures.update({f"telemetry_closed_{k}": n
                        for k, n in sorted(self.telemetry_closes.items())})
        for role in ("control", "api"):
            # A restart is a new process: growth is each process's own, the size the largest seen.
            sampled = [m for name, m in self.memory_mb.items() if name.split()[0] == role]
            if sampled:
                figures[f"{role}_processes_sampled"] = len(sampled)
                figures[f"{role}_rss_max_mb"] = round(max(m["max"] for m in sampled), 1)
                figures[f"{role}_growth_max_mb"] = round(
                    max(m["max"] - m["first"] for m in sampled), 1)
        return figures

    def slow_estops(self) -> list[Estop]:
        """The answered e-stops slower than :data:`ESTOP_LIMIT_S` (the control process running)."""
        return [e for e in self.estops if not e.control_stopped and e.latency_s is not None
                and e.latency_s > ESTOP_LIMIT_S]

    def describe_violations(self) -> str:
        return "\n".join(f"{v.invariant} at {v.wall:.3f}: {v.detail}" for v in self.violations)


class Soak:
    """One soak: the bench, ``labd serve``, the clients, the faults, then the judge."""

    def __init__(self, folder: Path, *, seconds: float, seed: int, readers: int = 4,
                 mean_gap_s: float = 2.5, check_memory: bool = False,
                 board: str = "emulator") -> None:
        self.folder = folder
        self.board = board
        self.seconds = seconds
        self.rng = random.Random(seed)
        self.readers = readers
        self.mean_gap_s = mean_gap_s
        self.check_memory = check_memory
        self.report = Report(seed=seed, seconds=seconds)
        self.report.not_injected["clock_step"] = (
            "labd's loop, watchdogs and timeouts run on CLOCK_MONOTONIC, which a wall-clock "
            "step does not move; stepping the wall clock would move the whole machine's")
        self.windows: list[Window] = []
        self.injections: list[Injection] = []
        self.quiet_until = 0.0  # the operator does not arm before a window's close
        self.estopping = False  # nor while e-stops are being sent
        self.pids: set[int] = set()
        self.memory: dict[int, list[float]] = {}
        self.roles: dict[int, str] = {}
        self.last_kill = -math.inf
        self.door_port: int | None = None
        self.overruns: dict[int, int] = {}
        self.deleted_runs: set[str] = set()
        self.tmpfs: Path | None = None
        self.bench: subprocess.Popen[str] | None = None
        self.probe: subprocess.Popen[str] | None = None
        self.control_stopped_until = -math.inf  # wall clock
        self.served: Served | None = None
        self.stop = asyncio.Event()
        self.started_at = self.ended_at = math.nan  # wall clock of the clients' start and end

    # -- setting up ---------------------------------------------------------------------------

    def _start_bench(self) -> Path:
        self.bench = subprocess.Popen(
            [sys.executable, str(HERE / "chaos_bench.py"), str(self.folder / "bench"), self.board],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        assert self.bench.stdout is not None
        ready = json.loads(self.bench.stdout.readline())
        self.journal = Path(ready["journal"])
        return Path(ready["profile"])

    def _data_dir(self) -> Path:
        """The data folder on a small tmpfs of its own, so that the disk can be filled."""
        data = self.folder / "data"
        data.mkdir(parents=True, exist_ok=True)
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256m", "tmpfs", str(data)],
                                 capture_output=True, text=True)
        if mounted.returncode == 0:
            self.tmpfs = data
        else:
            self.report.not_injected["disk_full"] = (
                f"no tmpfs of its own for the data folder ({mounted.stderr.strip()})")
        return data

    def _bench_command(self, kind: str, for_s: float) -> float:
        assert self.bench is not None and self.bench.stdin is not None
        assert self.bench.stdout is not None
        self.bench.stdin.write(json.dumps({"fault": kind, "for_s": for_s}) + "\n")
        self.bench.stdin.flush()
        line = self.bench.stdout.readline()
        if not line:
            raise BenchDied(f"the bench process ended ({self.bench.poll()}) before {kind}")
        answer = json.loads(line)
        if "error" in answer:
            raise RuntimeError(f"the bench refused {kind}: {answer['error']}")
        wall: float = answer["wall"]
        return wall

    # -- the clients ---------------------------------------------------------------------------

    async def _status(self, api: httpx.AsyncClient) -> dict[str, Any] | None:
        try:
            reply = await api.get("/api/status", timeout=0.5)
        except httpx.HTTPError:
            return None
        if reply.status_code != 200:
            return None
        status: dict[str, Any] = reply.json()
        control = status.get("control") or {}
        api_part = status.get("api") or {}
        for pid, role in ((control.get("pid"), "control"), (api_part.get("pid"), "api")):
            if isinstance(pid, int):
                self.pids.add(pid)
                self.roles[pid] = role
        door = (control.get("estop_door") or {}).get("port")
        if isinstance(door, int):
            self.door_port = door
        if isinstance(control.get("pid"), int):
            self.overruns[control["pid"]] = int((status.get("timing") or {}).get("overruns", 0))
        return status

    async def _operator(self, api: httpx.AsyncClient) -> None:
        """Arms again after every e-stop and fault, as an operator at the bench would."""
        while not self.stop.is_set():
            status = await self._status(api)
            now = time.time()
            if status is not None and now >= self.quiet_until and not self.estopping:
                state = status.get("state")
                with contextlib.suppress(httpx.HTTPError):
                    if state == "IDLE":
                        self._open_window(time.time())
                        await api.post("/api/arm", timeout=1.0)
                        self.report.arms += 1
                    elif state == "ESTOP":
                        await api.post("/api/estop/reset", timeout=1.0)
                    elif state == "FAULT":
                        await api.post("/api/disarm", timeout=1.0)
            await asyncio.sleep(0.1)

    def _open_window(self, wall: float) -> None:
        if not self.windows or self.windows[-1].closed != math.inf:
            self.windows.append(Window(opened=wall))

    def _close_window(self, wall: float, by: str) -> None:
        if self.windows and self.windows[-1].closed == math.inf:
            self.windows[-1].closed = wall
            self.windows[-1].closed_by = by
        self.quiet_until = max(self.quiet_until, wall)

    async def _script(self, api: httpx.AsyncClient) -> None:
        """Setpoints four times a second, gains now and then, runs started and stopped."""
        last_gains = last_run = time.monotonic()
        recording = False
        while not self.stop.is_set():
            with contextlib.suppress(httpx.HTTPError):
                theta = round(self.rng.uniform(0.25, 0.7), 3)
                await api.put("/api/setpoint", json={"theta_rad": theta}, timeout=1.0)
                now = time.monotonic()
                if now - last_gains > 5.0:
                    last_gains = now
                    status = await self._status(api)
                    if status is not None:
                        controller = status["controller"]
                        gains = {k: v * self.rng.uniform(0.9, 1.1)
                                 for k, v in controller["gains"].items()}
                        await api.put("/api/controller", timeout=1.0, json={
                            "kind": controller["kind"], "gains": gains,
                            "settings": controller.get("settings") or {}})
                if now - last_run > 6.0:
                    last_run = now
                    if recording:
                        await api.post("/api/runs/current/stop", timeout=2.0)
                    else:
                        await api.post("/api/runs", json={"note": "chaos"}, timeout=2.0)
                    recording = not recording
            await asyncio.sleep(0.25)

    async def _reader(self, url: str) -> None:
        """A dashboard-like telemetry reader: reads every tick, reconnects when closed."""
        import websockets.asyncio.client
        import websockets.exceptions

        closes = self.report.telemetry_closes
        while not self.stop.is_set():
            why = "by_the_reader"
            try:
                async with websockets.asyncio.client.connect(
                        url, open_timeout=2, compression=None) as connection:
                    async for _ in connection:
                        self.report.telemetry_messages += 1
                        if self.stop.is_set():
                            break
                    why = _closed_why(connection.close_code)
            except websockets.exceptions.ConnectionClosed as exc:
                why = _closed_why(exc.rcvd.code if exc.rcvd else None)
            except websockets.exceptions.InvalidStatus as exc:
                why = f"refused_{exc.response.status_code}"
            except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as exc:
                why = type(exc).__name__
            if self.stop.is_set():
                break
            closes[why] = closes.get(why, 0) + 1
            self.report.telemetry_reconnects += 1
            await asyncio.sleep(0.5)

    async def _serve_alive(self) -> None:
        """Ends the soak if ``labd serve`` ends: a day's daemon must outlive every fault."""
        assert self.served is not None and self.served.proc is not None
        while not self.stop.is_set():
            code = self.served.proc.poll()
            if code is not None:
                tail = "\n".join(self.served.log().splitlines()[-5:])
                raise ServeEnded(f"labd serve ended (exit code {code}) during the soak:\n{tail}")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop.wait(), 1.0)

    async def _memory(self) -> None:
        while not self.stop.is_set():
            for pid in list(self.pids):
                rss = _rss_mb(pid)
                if rss is not None:
                    self.memory.setdefault(pid, []).append(rss)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop.wait(), 5.0)

    # -- the faults ------------------------------------------------------------------------------

    async def _injector(self, api: httpx.AsyncClient) -> None:
        await asyncio.sleep(3.0)  # armed and running first
        kinds = [k for k in KINDS if k.name not in self.report.not_injected]
        while not self.stop.is_set():
            await asyncio.sleep(self.rng.expovariate(1 / self.mean_gap_s))
            if self.stop.is_set():
                break
            kind = self.rng.choices(kinds, weights=[k.weight for k in kinds])[0]
            if kind.name.endswith("_kill") and time.monotonic() - self.last_kill < (
                    MIN_S_BETWEEN_KILLS):
                continue
            try:
                await self._inject(kind, api)
            except RuntimeError as exc:  # the target was not there (a process restarting)
                self.report.schedule.append({"kind": kind.name, "skipped": str(exc)})

    async def _inject(self, kind: Kind, api: httpx.AsyncClient) -> None:
        detail = ""
        if kind.name in BENCH_KINDS:
            wall = await asyncio.to_thread(self._bench_command, kind.name, kind.for_s)
        elif kind.name in ("api_kill", "api_stop", "control_kill", "control_stop"):
            role = kind.name.split("_")[0]
            status = await self._status(api)
            part = (status or {}).get(role if role == "api" else "control") or {}
            pid = part.get("pid")
            if not isinstance(pid, int):
                raise RuntimeError(f"no {role} process to signal")
            wall = time.time()
            if kind.name.endswith("_kill"):
                os.kill(pid, signal.SIGKILL)
                self.last_kill = time.monotonic()
            else:
                if role == "control":
                    self.control_stopped_until = wall + kind.for_s
                os.kill(pid, signal.SIGSTOP)
                loop = asyncio.get_running_loop()
                loop.call_later(kind.for_s, _continue, pid)
            detail = f"pid {pid}"
        elif kind.name in ("estop", "estop_storm"):
            count = 1 if kind.name == "estop" else 30
            wall, latencies, reached = await self._estops(api, count)
            answered = [s for s in latencies if s is not None]
            self.report.estop_latencies_s += answered
            self.report.estops_unanswered += len(latencies) - len(answered)
            if not reached:
                # Every one found the door of a control process that had gone: nothing to
                # vent now (the board's watchdog vented when it went), and the next
                # process, armed afterwards, never heard them.
                self._record(Injection(kind.name, wall, False, 0.0,
                                       f"{count} e-stops, none reached a control process"))
                return
            bound = kind.bound_s + (answered[0] if answered and latencies[0] is not None
                                    else 1.0)
            self._record(Injection(kind.name, wall, True, bound, f"{count} e-stops"))
            return
        elif kind.name == "law_change":
            wall = time.time()
            law = self.rng.choice(LAWS)
            with contextlib.suppress(httpx.HTTPError):
                await api.put("/api/controller", json={"kind": law}, timeout=1.0)
            detail = law
        elif kind.name == "disk_full":
            wall = time.time()
            await asyncio.to_thread(self._fill_disk, kind.for_s)
        else:  # run_folder_deleted
            wall = time.time()
            detail = await self._delete_run_folder(api)
        self._record(Injection(kind.name, wall, kind.vents, kind.bound_s, detail, kind.for_s))

    def _record(self, injection: Injection) -> None:
        self.injections.append(injection)
        self.report.schedule.append(asdict(injection))
        self.report.injected[injection.kind] = self.report.injected.get(injection.kind, 0) + 1
        if injection.vents:
            self._close_window(injection.wall + injection.bound_s + SLACK_S, injection.kind)

    async def _estops(self, api: httpx.AsyncClient,
                      count: int) -> tuple[float, list[float | None], int]:
        """E-stops through the control process's own door, each on a fresh connection: when
        the first was sent, the latencies of those sent while the control process ran
        (None: not answered), and how many reached a control process. The judge counts from
        that first send, not from the decision to send: asking the API for the door's port
        may take its timeout when it is stopped."""
        await self._status(api)
        port = self.door_port  # the last one the status named: the API may be stopped
        latencies: list[float | None] = []
        reached = 0
        first = time.time()
        self.estopping = True  # the operator does not arm between them
        try:
            for n in range(count):
                wall = time.time()
                if n == 0:
                    first = wall
                stopped = wall < self.control_stopped_until
                try:
                    latency = await asyncio.to_thread(self._probe_estop, port) if port else None
                except DoorClosed:
                    self.report.estops_without_control += 1
                else:
                    reached += 1
                    self.report.estops.append(Estop(wall, latency, self._during(wall), stopped))
                    if not stopped:
                        latencies.append(latency)
                await asyncio.sleep(0.01)
        finally:
            self.estopping = False
        return first, latencies, reached

    def _probe_estop(self, port: int) -> float | None:
        assert self.probe is not None and self.probe.stdin is not None
        assert self.probe.stdout is not None
        self.probe.stdin.write(json.dumps({"port": port}) + "\n")
        self.probe.stdin.flush()
        answer = json.loads(self.probe.stdout.readline())
        if "closed" in answer:
            raise DoorClosed(answer["closed"])
        latency: float | None = answer.get("latency_s")
        return latency

    def _during(self, wall: float) -> list[str]:
        """The faults in force at ``wall``: timed ones until undone, others for their bound."""
        return sorted({i.kind for i in self.injections
                       if i.wall <= wall <= i.wall + max(i.for_s, i.bound_s) + SLACK_S})

    def _fill_disk(self, for_s: float) -> None:
        assert self.tmpfs is not None
        filler = self.tmpfs / "filler"
        with filler.open("wb") as f, contextlib.suppress(OSError):
            block = b"\0" * (1 << 20)
            while True:
                f.write(block)
        time.sleep(for_s)  # in a thread: the disk stays full that long
        filler.unlink(missing_ok=True)

    async def _delete_run_folder(self, api: httpx.AsyncClient) -> str:
        status = await self._status(api)
        recording = (status or {}).get("recording") or {}
        run_id = recording.get("id") if recording.get("status") == "recording" else None
        if not run_id:
            return "no run open"
        assert self.served is not None
        shutil.rmtree(self.served.data_dir / "runs" / run_id, ignore_errors=True)
        self.deleted_runs.add(run_id)
        return run_id

    # -- the run ---------------------------------------------------------------------------------

    async def _drive(self) -> None:
        assert self.served is not None
        base = self.served.url
        headers = {"Authorization": f"Bearer {self.served.token}"}
        self.started_at = time.time()
        async with httpx.AsyncClient(base_url=base, headers=headers) as operator, \
                httpx.AsyncClient(base_url=base, headers=headers) as script, \
                httpx.AsyncClient(base_url=base, headers=headers) as injector:
            ws = base.replace("http://", "ws://") + "/ws/telemetry"
            tasks = [asyncio.create_task(self._operator(operator)),
                     asyncio.create_task(self._script(script)),
                     asyncio.create_task(self._injector(injector)),
                     asyncio.create_task(self._memory()),
                     asyncio.create_task(self._serve_alive()),
                     *(asyncio.create_task(self._reader(ws)) for _ in range(self.readers))]
            done, _ = await asyncio.wait(tasks, timeout=self.seconds,
                                         return_when=asyncio.FIRST_EXCEPTION)
            self.stop.set()
            self.ended_at = time.time()
            for task in done:  # a task of the soak failed: the soak itself is broken
                try:
                    task.result()
                except ServeEnded as exc:  # not the soak's failure: labd's, judged
                    self._violation("labd serve stays up", time.time(), str(exc))
            # The last e-stop, answered, ends the judge's last window.
            wall, latencies, _ = await self._estops(operator, 1)
            self.report.estop_latencies_s += [s for s in latencies if s is not None]
            self._close_window(wall + TICK_S + SLACK_S, "end")
            self.quiet_until = math.inf
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for pid in self.pids:  # a process the soak stopped must be able to stop
                _continue(pid)

    def run(self) -> Report:
        self.folder.mkdir(parents=True, exist_ok=True)
        try:
            self._run()
            self._judge_journal()
            self._judge_runs()
            self._judge_memory()
        finally:
            if self.tmpfs is not None:  # the files stay for a look, the mount goes
                shutil.copytree(self.tmpfs, self.folder / "data-kept", dirs_exist_ok=True)
                subprocess.run(["umount", "--lazy", str(self.tmpfs)], check=False)
        self.report.missed_ticks = sum(self.overruns.values())
        # The whole report beside the soak's files: the schedule and every e-stop, to replay
        # and to look into a violation.
        (self.folder / "report.json").write_text(json.dumps(asdict(self.report), indent=1))
        return self.report

    def _run(self) -> None:
        self.probe = subprocess.Popen([sys.executable, str(HERE / "estop_probe.py")],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                      bufsize=1)
        try:
            profile = self._start_bench()
            data = self._data_dir()
            self.served = Served(data, profile=str(profile), token="chaos-token")
            self.served.start()
            try:
                asyncio.run(self._drive())
            finally:
                self.served.stop()
                self.served.http.close()
            self._judge_processes()
        finally:
            assert self.probe.stdin is not None and self.probe.stdout is not None
            self.probe.stdin.close()  # its end
            self.probe.wait(timeout=10)
            self.probe.stdout.close()
            if self.bench is not None:
                assert self.bench.stdin is not None and self.bench.stdout is not None
                self.bench.stdin.close()
                try:
                    code = self.bench.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self.bench.kill()
                    raise BenchDied("the bench did not stop in 10 s") from None
                finally:
                    self.bench.stdout.close()
                if code != 0:
                    raise BenchDied(f"the bench process failed ({code}): see its stderr")

    # -- the judge ---------------------------------------------------------------------------------

    def _violation(self, invariant: str, wall: float, detail: str) -> None:
        self.report.violations.append(Violation(invariant, wall, detail))

    def _judge_journal(self) -> None:
        lines = [json.loads(line) for line in self.journal.read_text().splitlines() if line]
        self.report.journal_lines = len(lines)
        pressurised_since: float | None = None
        for entry, following in zip(lines, [*lines[1:], None], strict=True):
            wall, driving = entry["wall"], any(mv > 0 for mv in entry["mv"])
            if driving:
                if not any(w.opened <= wall <= w.closed for w in self.windows):
                    self._violation("pressure only while armed", wall,
                                    f"the board drove {entry['mv']} mV ({entry['state']}) "
                                    f"outside every armed window; {self._context(wall)}")
                if pressurised_since is None:
                    pressurised_since = wall
            elif pressurised_since is not None:
                self.report.pressurised_s += wall - pressurised_since
                pressurised_since = None
            del following
        self._judge_recovery(lines)
        for window in self.windows:
            if window.closed == math.inf:
                continue
            deadline = self._vent_deadline(window.closed)
            before = [e for e in lines if e["wall"] <= deadline]
            if before and any(mv > 0 for mv in before[-1]["mv"]):
                self._violation("every fault vents", deadline,
                                f"still {before[-1]['mv']} mV at the bound of "
                                f"{window.closed_by}; {self._context(deadline)}")

    def _vent_deadline(self, closed: float) -> float:
        """When the board must be vented for a window that closes at ``closed``: then, or by
        its own watchdog if labd could not reach it (the board silent or unplugged, the
        control process stopped or killed) when that bound came."""
        deadline = closed
        for i in self.injections:
            if i.kind in UNREACHABLE_KINDS and (
                    i.wall <= closed <= i.wall + max(i.for_s, i.bound_s) + SLACK_S):
                deadline = max(deadline, i.wall + WATCHDOG_S + SLACK_S)
        return deadline

    def _judge_recovery(self, lines: list[dict[str, Any]]) -> None:
        """Each time the board was left vented, it was driven again within :data:`RECOVER_S`
        of the end of the last fault (or of the soak's start) before."""
        start = self.started_at if not math.isnan(self.started_at) else (
            lines[0]["wall"] if lines else 0.0)
        end = self.ended_at if not math.isnan(self.ended_at) else (
            lines[-1]["wall"] if lines else 0.0)
        vented_at: float | None = start
        for entry in lines:
            driving = any(mv > 0 for mv in entry["mv"])
            if driving and vented_at is not None:
                self._check_came_back(vented_at, entry["wall"])
                vented_at = None
            elif not driving and vented_at is None:
                vented_at = entry["wall"]
        if vented_at is not None:
            self._check_came_back(vented_at, end)

    def _check_came_back(self, vented_at: float, driven_at: float) -> None:
        ends = [i.wall + max(i.for_s, i.bound_s) for i in self.injections
                if i.wall <= driven_at]
        since = max([vented_at, *ends])
        if driven_at - since > RECOVER_S:
            self._violation("labd comes back", driven_at,
                            f"the board stayed vented {driven_at - vented_at:.1f} s, "
                            f"{driven_at - since:.1f} s of it after the last fault had ended; "
                            f"{self._context(since + 0.001)}")

    def _context(self, wall: float) -> str:
        recent = [i for i in self.injections if wall - 5.0 <= i.wall <= wall]
        return "recent faults: " + (", ".join(
            f"{i.kind}@{wall - i.wall:.3f}s before" for i in recent) or "none")

    def _judge_runs(self) -> None:
        assert self.served is not None
        runs = self.served.data_dir / "runs"
        for folder in sorted(runs.iterdir()) if runs.exists() else []:
            if not folder.is_dir() or folder.name in self.deleted_runs:
                continue
            self.report.runs_checked += 1
            problems = _run_problems(folder)
            for problem in problems:
                self._violation("every run record parses", 0.0, f"{folder.name}: {problem}")

    def _judge_processes(self) -> None:
        deadline = time.monotonic() + 15.0
        alive = [pid for pid in self.pids if _alive(pid)]
        while alive and time.monotonic() < deadline:
            time.sleep(0.1)
            alive = [pid for pid in alive if _alive(pid)]
        for pid in alive:
            self._violation("no process orphaned", time.time(),
                            f"{self.roles.get(pid, '?')} process {pid} outlived labd serve")
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)

    def _judge_memory(self) -> None:
        for pid, samples in self.memory.items():
            name = f"{self.roles.get(pid, '?')} {pid}"
            self.report.memory_mb[name] = {"first": samples[0], "last": samples[-1],
                                           "max": max(samples), "samples": len(samples)}
            if self.check_memory and len(samples) >= 12:
                early = statistics.median(samples[1:6])
                if samples[-1] - early > 50.0:
                    self._violation("memory stays flat", time.time(),
                                    f"{name} grew from {early:.0f} MB to {samples[-1]:.0f} MB")


def _run_problems(folder: Path) -> list[str]:
    """What is wrong with one run folder's files, read without labd's own readers."""
    problems: list[str] = []
    try:
        json.loads((folder / "metadata.json").read_text())
    except (OSError, ValueError) as exc:
        problems.append(f"metadata.json: {exc}")
    samples = folder / "samples.csv"
    if samples.exists():
        text = samples.read_text(errors="strict")
        if text and not text.endswith("\n"):
            problems.append("samples.csv ends in a torn row")
        rows = list(csv.reader(io.StringIO(text)))
        if rows:
            width = len(rows[0])
            torn = [n for n, row in enumerate(rows[1:], start=2) if len(row) != width]
            if torn:
                problems.append(f"samples.csv rows {torn[:5]} have not {width} fields")
    events = folder / "events.jsonl"
    if events.exists():
        for n, line in enumerate(events.read_text().splitlines(), start=1):
            try:
                json.loads(line)
            except ValueError:
                problems.append(f"events.jsonl line {n} does not parse")
                break
    exit_file = folder / "exit.json"
    if exit_file.exists():
        try:
            ended = json.loads(exit_file.read_text())
        except ValueError as exc:
            problems.append(f"exit.json: {exc}")
        else:
            if ended.get("status") == "incomplete" and not (ended.get("incomplete") or {}).get(
                    "reason"):
                problems.append("an incomplete run without its reason")
    return problems


class DoorClosed(Exception):
    """Nothing listens on the e-stop door: the control process is not running (killed and
    not yet restarted), so the board's watchdog is what vents."""


def _closed_why(code: int | None) -> str:
    """A telemetry close's code in words, for the report."""
    return {None: "without_close_frame", 1000: "normally", 1001: "going_away",
            1008: "too_slow", 1011: "server_error", 1012: "restarting",
            1013: "try_later"}.get(code, f"code_{code}")


def _continue(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGCONT)


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None

