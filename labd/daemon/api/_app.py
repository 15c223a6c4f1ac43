"""The API process's application: REST under /api, telemetry under /ws, the dashboard at /.

``create_app(settings, port)`` serves the control side that ``port`` reaches: the control
process over its socket in ``labd serve`` (:class:`ControlLink`), or one run in the same
process by ``labd.daemon.testing`` (tests, and embedding in a script).

Everything a client can make this process hold is bounded: HTTP connections and the time they
may stay silent (``_guard.py``), body size, run metadata, WebSocket clients, figure children.
File work runs in threads, never on the event loop's thread.
"""

import asyncio
import contextlib
import hmac
import logging
import os
import socket
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, HTTPException, Query, Request, Response, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from starlette.websockets import WebSocketDisconnect

from labd import __version__
from labd.core import shipped_data_dir
from labd.daemon._settings import Settings
from labd.daemon.api._figure_jobs import FigureJobs
from labd.daemon.api._guard import BodyLimit, HostAllowList
from labd.daemon.api._link import ControlRefused, ControlUnavailable
from labd.daemon.channel import (
    ControllerUpdate,
    ControlPort,
    DisturbanceUpdate,
    RunStart,
    SetpointUpdate,
)
from labd.model import Chain, DisturbanceKind
from labd.profiles import Profile, load_profile
from labd.runs import RunIndexReader, RunNotFound, RunRecorder, Snapshot, State
from labd.viz import VizServer, VizUnavailable

log = logging.getLogger("labd.api")
WEB_DIR = shipped_data_dir("web")  # found in a wheel too

#: Bodies are commands: the largest is a run start with 64 KiB of metadata.
MAX_BODY_BYTES = 256 * 1024
#: Telemetry clients at once (each costs a send per tick); more are refused with a reason.
MAX_WEBSOCKETS = 64
RUN_PAGE_DEFAULT = 50
RUN_PAGE_MAX = 500


@dataclass
class TelemetryQueue:
    """A per-client bounded queue that drops the oldest message when full."""

    every: int = 1
    queue: asyncio.Queue[str] = field(default_factory=lambda: asyncio.Queue(64))
    dropped: int = 0

    def offer(self, message: str) -> None:
        """Enqueue without waiting; evict the oldest message if the client lags."""
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(message)


class TelemetryHub:
    """Fans each tick's message out to the WebSocket clients and hands it to the 3D view."""

    def __init__(self, max_clients: int = MAX_WEBSOCKETS) -> None:
        self.max_clients = max_clients
        self.clients: list[TelemetryQueue] = []
        self.refused = 0
        self.viz: VizServer | None = None

    def publish(self, text: str, message: dict[str, Any]) -> None:
        """One tick's telemetry message (verbatim and parsed); never blocks."""
        tick = int(message.get("tick", 0))
        for client in self.clients:
            if tick % client.every == 0:
                client.offer(text)
        if self.viz is not None:
            self.viz.publish(_snapshot_of(message))


def _snapshot_of(message: dict[str, Any]) -> Snapshot:
    def number(value: Any) -> float:
        return float("nan") if value is None else float(value)

    q = message.get("q")
    return Snapshot(
        t=number(message["t"]), tick=int(message["tick"]), state=State(message["state"]),
        theta=number(message["theta"]), theta_d=number(message["theta_d"]),
        theta_dot=number(message["theta_dot"]), phi=number(message["phi"]),
        phi_d=number(message["phi_d"]), u=number(message["u"]),
        estimate=None if message.get("estimate") is None else float(message["estimate"]),
        estimate_kind=message.get("estimate_kind"), controller=message.get("controller", ""),
        q=None if q is None else tuple(number(x) for x in q),
        disturbance=message.get("disturbance", "none"), fault=message.get("fault"),
        simulated=bool(message.get("simulated", True)),
    )


def _door_url(request: Request, status: dict[str, Any]) -> str | None:
    """The control process's own e-stop port, as this client reaches the daemon's host."""
    door = (status.get("control") or {}).get("estop_door") or {}
    if not door.get("port"):
        return None
    host = request.url.hostname or "127.0.0.1"
    shown = f"[{host}]" if ":" in host else host
    return f"{request.url.scheme}://{shown}:{door['port']}/api/estop"


def _client(request: Request | WebSocket) -> str:
    named = request.headers.get("x-labd-client", "")[:64]
    peer = f"{request.client.host}:{request.client.port}" if request.client else "unknown"
    return f"{named} ({peer})" if named else peer


def allowed_hosts(settings: Settings) -> list[str]:
    """Host names the API answers to: loopback, the bound address, the operator's names."""
    hosts = ["localhost", "127.0.0.1", "::1", settings.host, *settings.allowed_hosts]
    if settings.host in ("0.0.0.0", "::"):  # every interface: the machine's own names too
        name = socket.gethostname()
        hosts += [name, socket.getfqdn(name)]
    return [h for h in hosts if h]


def _quiet_resource_errors(loop: asyncio.AbstractEventLoop) -> None:
    """Out of file descriptors: one log line per 10 s, not a traceback per refused accept."""
    previous = loop.get_exception_handler()
    last = [0.0]

    def handler(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        if context.get("message") == "socket.accept() out of system resource":
            now = loop.time()
            if now - last[0] > 10.0:
                last[0] = now
                log.warning("out of file descriptors: new connections wait (%s)",
                            context.get("exception"))
            return
        if previous is not None:
            previous(loop, context)
        else:
            loop.default_exception_handler(context)

    loop.set_exception_handler(handler)


def create_app(settings: Settings, port: ControlPort, profile: Profile | None = None, *,
               on_ready: Callable[[dict[str, Any]], None] | None = None) -> FastAPI:
    """The API for ``settings``, reaching the control side through ``port``.

    ``profile`` overrides ``settings.profile``. ``on_ready`` is called with
    ``{"viz_url": ...}`` once the lifespan has started.
    """
    profile = profile if profile is not None else load_profile(settings.profile)
    bearer = HTTPBearer(auto_error=False)
    hub = TelemetryHub()
    figures = FigureJobs()
    recorder_reader = RunRecorder(settings.data_dir)  # reads run folders; records nothing
    index = RunIndexReader(recorder_reader.runs_dir)
    plant = profile.plant
    chain = Chain.paper(plant.joints, length=plant.length_m, mass=plant.mass_kg,
                        stiffness=plant.stiffness_n_m_per_rad,
                        damping=plant.damping_n_m_s_per_rad)

    def require_token(
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    ) -> None:
        supplied = credentials.credentials if credentials is not None else ""
        if not hmac.compare_digest(supplied.encode(), settings.token.encode()):
            raise HTTPException(status_code=401, detail="missing or wrong bearer token",
                                headers={"WWW-Authenticate": "Bearer"})

    TokenDep = Annotated[None, Depends(require_token)]

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        _quiet_resource_errors(asyncio.get_running_loop())
        app.state.viz_url = None
        figure_task = asyncio.create_task(figures.run(), name="labd-figures")
        viz: VizServer | None = None
        try:
            await port.start(hub.publish, timeout_s=60.0)  # the control may be starting too
            if settings.viz:
                # On the bench only the tip is measured: the shape comes from (21) with the
                # estimate, read as the paper's experiments' disturbance, a tip mass.
                assumed: DisturbanceKind = "none" if profile.tier == "sim" else "tip_force"
                try:
                    viz = await asyncio.to_thread(
                        VizServer, chain, host=settings.viz_host, port=settings.viz_port,
                        assumed_disturbance=assumed, allowed_hosts=allowed_hosts(settings),
                        allowed_origins=settings.allowed_origins)
                except VizUnavailable as exc:  # viser is the optional `viz` extra
                    log.warning("3D view off: %s", exc)
                else:
                    app.state.viz_url = viz.url
                    hub.viz = viz
                    log.info("3D view at %s", viz.url)
            await asyncio.to_thread(index.refresh)
            if on_ready is not None:
                on_ready({"viz_url": app.state.viz_url})
            yield
        finally:
            await figures.wait_idle(20.0)  # let figures being drawn finish, within reason
            figure_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await figure_task
            hub.viz = None
            if viz is not None:
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(viz.stop)  # the 3D view's stop can take seconds
            await port.close()

    # fastapi-offline serves Swagger UI and ReDoc from the package, not a CDN: the lab's
    # machine may have no internet, and the dashboard's pages fetch nothing from outside.
    app = FastAPIOffline(title="labd", version=__version__, lifespan=lifespan,
                         description="Lab-control daemon for pneumatic soft continuum "
                         "manipulators. Writes need `Authorization: Bearer <token>`; e-stop "
                         "does not.")
    app.state.hub = hub
    app.state.port = port
    app.state.figures = figures
    app.state.index = index

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {"field": ".".join(str(p) for p in e["loc"] if p != "body"), "message": e["msg"],
             "type": e["type"]} for e in exc.errors()
        ]
        summary = "; ".join(f"{e['field'] or 'body'}: {e['message']}" for e in errors)
        return JSONResponse(status_code=422, content={"detail": summary, "errors": errors})

    def link_of(request: Request) -> ControlPort:
        link: ControlPort = request.app.state.port
        return link

    LinkDep = Annotated[ControlPort, Depends(link_of)]

    async def ask(link: ControlPort, op: str, args: dict[str, Any] | None = None,
                  client: str | None = None) -> Any:
        try:
            return await link.request(op, args, client)
        except ControlRefused as exc:
            raise HTTPException(status_code=exc.status, detail=exc.detail) from exc
        except ControlUnavailable as exc:
            raise HTTPException(status_code=503, detail=str(exc)) from exc

    @app.get("/api/status", tags=["status"])
    async def status(request: Request, link: LinkDep) -> Any:
        """The whole state of the daemon, as the dashboard shows it."""
        merged = link.merged_status()
        if merged is None or not link.connected.is_set():
            return JSONResponse(status_code=503, content={
                "state": "UNAVAILABLE", "detail": link.unavailable_reason()})
        merged["viz_url"] = request.app.state.viz_url
        merged["estop_url"] = _door_url(request, merged)
        guard = getattr(request.app.state, "guard", None)
        merged["api"] = {"pid": os.getpid(), "websockets": len(hub.clients),
                         "connections": guard.stats() if guard is not None else None,
                         "websockets_refused": hub.refused, "figures": figures.stats(),
                         "control_links": link.connects}
        return merged

    @app.put("/api/setpoint", tags=["control"])
    async def put_setpoint(body: SetpointUpdate, request: Request, link: LinkDep,
                           _: TokenDep) -> Any:
        """Set theta_d (and optionally the bending plane and a ramp)."""
        return await ask(link, "setpoint", body.model_dump(), _client(request))

    @app.put("/api/controller", tags=["control"])
    async def put_controller(body: ControllerUpdate, request: Request, link: LinkDep,
                             _: TokenDep) -> Any:
        """Switch the law or its gains; the reply lists stability warnings."""
        return await ask(link, "controller", body.model_dump(), _client(request))

    def transition(name: str) -> Any:
        async def handler(request: Request, link: LinkDep, _: TokenDep) -> Any:
            return await ask(link, name, None, _client(request))
        handler.__name__ = name
        return handler

    for path, name, summary in (("/api/arm", "arm", "IDLE -> ARMED (then RUNNING)"),
                                ("/api/disarm", "disarm", "back to IDLE, vented"),
                                ("/api/estop/reset", "reset_estop", "ESTOP -> IDLE")):
        app.post(path, tags=["safety"], summary=summary)(transition(name))

    @app.post("/api/estop", tags=["safety"], summary="E-stop: vent now, latch (no token)")
    async def estop(request: Request, link: LinkDep) -> Any:
        """Ungated: any client, any state."""
        return await ask(link, "estop", None, _client(request))

    @app.put("/api/sim/disturbance", tags=["simulation"])
    async def put_disturbance(body: DisturbanceUpdate, request: Request, link: LinkDep,
                              _: TokenDep) -> Any:
        """Attach or remove a disturbance on the simulated plant (a tip mass, say)."""
        return await ask(link, "disturbance", body.model_dump(), _client(request))

    @app.websocket("/ws/telemetry")
    async def telemetry(websocket: WebSocket, every: int = 1) -> None:
        """One JSON message per tick (or every N-th); a slow client loses the oldest."""
        await websocket.accept()
        if len(hub.clients) >= hub.max_clients:
            hub.refused += 1
            await websocket.close(code=1013, reason=f"labd serves at most {hub.max_clients} "
                                  "telemetry clients; try again later")
            return
        client = TelemetryQueue(every=max(1, min(every, 400)))
        hub.clients.append(client)

        async def drain_incoming() -> None:
            # Messages from clients mean nothing; read and drop them (malformed or not).
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return

        reader = asyncio.create_task(drain_incoming())
        try:
            while True:
                getter = asyncio.create_task(client.queue.get())
                done, _ = await asyncio.wait({getter, reader},
                                             return_when=asyncio.FIRST_COMPLETED)
                if reader in done:
                    getter.cancel()
                    break
                await websocket.send_text(getter.result())
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            reader.cancel()
            hub.clients.remove(client)

    _add_run_routes(app, TokenDep, LinkDep, ask, recorder_reader, index, figures)

    if WEB_DIR.is_dir():
        app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
    # Outermost first: the Host check, then the body limit (both before any route's work).
    app.add_middleware(BodyLimit, max_bytes=MAX_BODY_BYTES)
    app.add_middleware(HostAllowList, hosts=allowed_hosts(settings),
                       origins=settings.allowed_origins)
    return app


def _add_run_routes(app: FastAPI, token_dep: Any, link_dep: Any, ask: Any,
                    reader: RunRecorder, index: RunIndexReader, figures: FigureJobs) -> None:

    def recording_id(link: ControlPort) -> str | None:
        status = link.status or {}
        recording = status.get("recording")
        return recording.get("id") if isinstance(recording, dict) else None

    @app.post("/api/runs", tags=["runs"], status_code=201)
    async def start_run(body: RunStart, request: Request, link: link_dep, _: token_dep) -> Any:
        """Start recording (one run at a time)."""
        return await ask(link, "run_start", body.model_dump(), _client(request))

    @app.post("/api/runs/current/stop", tags=["runs"])
    async def stop_run(request: Request, link: link_dep, _: token_dep) -> Any:
        """Stop the recording in progress; its figure is drawn in the background."""
        run = await ask(link, "run_stop", None, _client(request))
        with contextlib.suppress(RunNotFound):  # a deleted run folder has no figures
            figures.submit(await asyncio.to_thread(reader.run_dir, run["id"]))
        return run

    def with_figures(entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
        out = []
        for entry in entries:
            entry = dict(entry)
            files = list(entry.get("files") or [])
            if "figures/panels.png" not in files and (
                    reader.runs_dir / entry["id"] / "figures" / "panels.png").is_file():
                files.append("figures/panels.png")
            entry["files"] = sorted(files)
            out.append(entry)
        return out

    @app.get("/api/runs", tags=["runs"])
    async def list_runs(
        response: Response,
        limit: Annotated[int, Query(ge=1, le=RUN_PAGE_MAX)] = RUN_PAGE_DEFAULT,
        before: Annotated[str | None, Query(max_length=40)] = None,
    ) -> Any:
        """Recorded runs, newest first, a page at a time (``before``: a run id)."""
        def page() -> tuple[list[dict[str, Any]], bool]:
            index.refresh()
            entries, more = index.page(limit, before)
            return with_figures(entries), more

        try:
            entries, more = await asyncio.to_thread(page)
        except KeyError as exc:
            raise HTTPException(404, detail=f"no run {before!r} to list before") from exc
        response.headers["X-Total-Count"] = str(len(index))
        if more and entries:
            response.headers["Link"] = (f'</api/runs?limit={limit}&before={entries[-1]["id"]}>;'
                                        ' rel="next"')
        return entries

    @app.get("/api/runs/{run_id}", tags=["runs"])
    async def get_run(run_id: str, link: link_dep) -> Any:
        """One run and its files."""
        try:
            info = await asyncio.to_thread(reader.get_run, run_id)
        except (RunNotFound, ValueError) as exc:
            raise HTTPException(404, detail=f"no run {run_id!r}") from exc
        result: dict[str, Any] = info.to_json()
        if run_id == recording_id(link):
            live = (link.status or {}).get("recording") or {}
            result.update(status="recording", rows_written=live.get("rows_written"),
                          rows_dropped=live.get("rows_dropped"), ended_at=None)
        return result

    @app.get("/api/runs/{run_id}/files/{name:path}", tags=["runs"])
    async def get_run_file(run_id: str, name: str) -> FileResponse:
        """A file of a run (CSV, JSON, JSONL, PNG)."""
        def find() -> Path | None:
            folder = Path(reader.run_dir(run_id)).resolve()
            try:
                path = (folder / name).resolve()
                return path if folder in path.parents and path.is_file() else None
            except (OSError, ValueError):  # a name the file system refuses: too long, NUL
                return None

        try:
            path = await asyncio.to_thread(find)
        except (RunNotFound, ValueError) as exc:
            raise HTTPException(404, detail=f"no run {run_id!r}") from exc
        if path is None:
            raise HTTPException(404, detail=f"run {run_id!r} has no file {name!r}")
        return FileResponse(path)
