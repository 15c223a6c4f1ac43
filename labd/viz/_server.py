"""The viser 3D view: a scene built once, updated from the loop's snapshots by a worker thread.

Threads (``shared/protocols/viser-notes.md``): viser runs its own thread and event loop; handle
setters are thread-safe and coalesced per property, so a slow browser gets the latest state and
no backlog. :meth:`VizServer.publish` only stores the snapshot and wakes the ``labd-viz`` worker
(latest wins); the worker reconstructs the shape and writes the handles at most ``max_rate_hz``
times a second, the only writer of every handle. Nothing here touches the caller's event loop.

Scene nodes (world units: mm, z up along the straight axis):

    /base               frame at the base of the manipulator
    /ground             grid in the base plane
    /robot              frame rotated by phi about z: the bending plane
    /robot/plane        faint grid in the bending plane (local x-z)
    /robot/links        batched cylinders: the stub and links 1..n
    /robot/joints       batched spheres: joints 1..n and the tip
    /robot/force        arrow at the tip: the estimated tip force (hidden when there is none)
    /setpoint           frame rotated by phi_d about z
    /setpoint/links     translucent batched cylinders: CC shape at theta_d (the ghost)
    /sensor             frame at the tip with the tracked orientation (theta, phi)
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from http import HTTPStatus
from types import TracebackType
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import numpy.typing as npt
import websockets.asyncio.server as ws_server

from labd.core import LabdError, is_loopback, same_origin_refusal
from labd.model import DISTURBANCE_KINDS, Chain, DisturbanceKind, Vector, quat_from_bending
from labd.viz._meshes import unit_cylinder, uv_sphere
from labd.viz._shape import (
    MM_PER_M,
    Shape,
    ShapeSource,
    chain_points_mm,
    constant_curvature,
    disturbance_kind,
    link_cylinders,
    plane_quat,
    reconstruct_shape,
)

if TYPE_CHECKING:
    import viser as viser_types

_log = logging.getLogger("labd.viz")

_LINK_COLOURS: dict[ShapeSource, tuple[int, int, int]] = {
    "plant": (52, 110, 190),  # the simulated plant's own joint angles
    "equilibrium": (225, 130, 30),  # reconstructed through (21) from the estimate
    "constant_curvature": (70, 150, 140),
}
_JOINT_COLOUR = (45, 45, 50)
_GHOST_COLOUR = (60, 170, 90)
_FORCE_COLOUR = (210, 35, 35)
_STATUS_PERIOD_S = 0.2  # the text panel changes at 5 Hz: per-frame text lags the geometry


class VizSnapshot(Protocol):
    """What the view reads from a tick: the attributes of ``labd.runs.Snapshot`` it uses.

    Angles in rad; ``q`` the simulated plant's joint angles (``None`` on the bench);
    ``estimate`` the law's disturbance estimate read as ``estimate_kind`` says
    (``"d0"``, ``"mean"`` = G+ d, ``"integral"``); ``disturbance`` a ``DisturbanceKind`` name.
    """

    @property
    def t(self) -> float: ...
    @property
    def state(self) -> str: ...
    @property
    def theta(self) -> float: ...
    @property
    def theta_d(self) -> float: ...
    @property
    def phi(self) -> float: ...
    @property
    def phi_d(self) -> float: ...
    @property
    def estimate(self) -> float | None: ...
    @property
    def estimate_kind(self) -> str | None: ...
    @property
    def q(self) -> tuple[float, ...] | None: ...
    @property
    def disturbance(self) -> str: ...
    @property
    def simulated(self) -> bool: ...


_SERVE_LOCK = threading.Lock()


@contextlib.contextmanager
def _origin_checked(hosts: set[str], origins: set[str]) -> Iterator[None]:
    """While viser starts its server, put the daemon's Host and Origin checks in front of it.

    viser has no hook for this; it calls ``websockets.asyncio.server.serve`` with its own
    ``process_request`` (which serves the page) while the constructor waits, so the wrapper
    is in place exactly for that call.
    """
    original = ws_server.serve
    lowered = {h.lower() for h in hosts}

    def serve(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        def checked(connection: Any, request: Any) -> Any:
            refusal = same_origin_refusal(request.headers.get("Host"),
                                          request.headers.get("Origin"), lowered, origins)
            if refusal is not None:
                return connection.respond(HTTPStatus.FORBIDDEN, refusal + "\n")
            return process_request(connection, request) if process_request else None

        return original(*args, process_request=checked, **kwargs)

    with _SERVE_LOCK:
        ws_server.serve = serve  # type: ignore[assignment,misc]
        try:
            yield
        finally:
            ws_server.serve = original  # type: ignore[misc]


class VizUnavailable(LabdError, ImportError):
    """viser is not installed: the 3D view is the ``viz`` extra (``pip install 'labd[viz]'``)."""


def _import_viser() -> Any:
    # Imported when a view starts: a headless install (the Docker image, --no-viz) has no
    # viser, and the rest of labd must not need it.
    try:
        import viser
    except ImportError as exc:
        raise VizUnavailable(
            "the 3D view needs viser, which is not installed: pip install 'labd[viz]' "
            "(or run labd serve --no-viz)") from exc
    return viser


class VizPortInUse(LabdError, OSError):
    """The port asked for is taken (viser would silently have moved to another one)."""


@dataclass(frozen=True)
class VizStats:
    """Counters of the view: snapshots published, frames drawn, snapshots skipped, errors."""

    published: int
    rendered: int
    skipped: int
    errors: int
    last_render_ms: float


class VizServer:
    """The viser 3D view of ``chain``, served at :attr:`url`.

    Args:
        chain: the rigid-link model drawn (lengths in m); the plant's chain on simulated
            profiles, so a snapshot's ``q`` has ``chain.n`` entries.
        host: address to bind; loopback by default (viser has no authentication).
        port: port to bind; 0 or ``None`` picks a free one. A given port that is taken raises
            :class:`VizPortInUse` instead of viser's silent move to the next one.
        max_rate_hz: most scene updates per second (the loop publishes at 40 Hz).
        assumed_disturbance: the direction ``f`` estimates are read against when the snapshot's
            ``disturbance`` is ``"none"`` (the bench): e.g. ``"tip_force"`` for a tip mass.
        force_scale_m_per_n: arrow length per newton of tip force [m/N]; default
            ``2 lT^2 / k``, so the force that bends the chain as much as ``k / lT`` does is
            drawn at twice the chain's length. The arrow is capped at 3 lT.
        quiet: swallow viser's banner and "Server stopped" lines on stdout (viser prints them
            even when not verbose; ``sys.stdout`` is redirected during start and stop).
        allowed_hosts, allowed_origins: as the daemon's (``labd.core.same_origin_refusal``):
            a request naming another ``Host`` (DNS rebinding) or a WebSocket from a page of
            another origin is refused with 403 before viser sees it.
    """

    def __init__(
        self,
        chain: Chain,
        *,
        host: str = "127.0.0.1",
        port: int | None = 0,
        max_rate_hz: float = 40.0,
        assumed_disturbance: DisturbanceKind = "none",
        force_scale_m_per_n: float | None = None,
        label: str = "labd 3D view",
        quiet: bool = True,
        allowed_hosts: Iterable[str] | None = None,
        allowed_origins: Iterable[str] = (),
    ) -> None:
        if not (max_rate_hz > 0 and math.isfinite(max_rate_hz)):
            raise ValueError(f"max_rate_hz must be positive, got {max_rate_hz}")
        if assumed_disturbance not in DISTURBANCE_KINDS:
            raise ValueError(f"unknown disturbance kind {assumed_disturbance!r}")
        self.chain = chain
        self.assumed_disturbance: DisturbanceKind = assumed_disturbance
        length_m = chain.total_length
        if force_scale_m_per_n is None:
            force_scale_m_per_n = 2 * length_m**2 / chain.stiffness
        self._force_scale_mm_per_n = MM_PER_M * force_scale_m_per_n
        self._length_mm = MM_PER_M * length_m
        self._period_s = 1.0 / max_rate_hz
        self._quiet = quiet
        if not is_loopback(host):
            _log.warning("the 3D view binds %s: viser has no authentication", host)

        viser = _import_viser()
        requested = int(port or 0)
        hosts = {"localhost", "127.0.0.1", "::1", host, *(allowed_hosts or ())}
        with self._stdout_quieted(), _origin_checked(hosts, set(allowed_origins)):
            self._server: viser_types.ViserServer = viser.ViserServer(
                host=host, port=requested, label=label, verbose=False)
        self._host = host
        self._port: int = self._server.get_port()
        if requested and self._port != requested:
            with self._stdout_quieted():
                self._server.stop()
            raise VizPortInUse(f"port {requested} on {host} is in use (viser took {self._port})")

        try:
            self._build_scene()
        except BaseException:
            with self._stdout_quieted():
                self._server.stop()
            raise
        self._latest: tuple[int, VizSnapshot] | None = None
        self._published = 0
        self._handled = 0
        self._rendered = 0
        self._skipped = 0
        self._errors = 0
        self._last_render_ms = 0.0
        self._warned: set[str] = set()
        self._ghost_key: tuple[float, float] | None = None
        self._status_due = 0.0
        self._status_pending: tuple[VizSnapshot, Shape] | None = None
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._done = threading.Condition()
        self._stopped = False
        self._worker = threading.Thread(target=self._run, name="labd-viz", daemon=True)
        self._worker.start()

    # ---- public API ------------------------------------------------------------------------

    @property
    def host(self) -> str:
        """The address viser is bound to."""
        return self._host

    @property
    def port(self) -> int:
        """The port viser is bound to."""
        return self._port

    @property
    def url(self) -> str:
        """The page's address, e.g. ``http://127.0.0.1:8080/``."""
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"http://{host}:{self._port}/"

    @property
    def stats(self) -> VizStats:
        """Counters since start."""
        return VizStats(
            published=self._published,
            rendered=self._rendered,
            skipped=self._skipped,
            errors=self._errors,
            last_render_ms=self._last_render_ms,
        )

    def publish(self, snapshot: VizSnapshot) -> None:
        """Hand the view the newest snapshot; returns at once (latest wins).

        Never blocks and never awaits: it stores a reference and sets an event. Call it from
        one thread (the loop's). After :meth:`stop` it does nothing.
        """
        if self._stopped:
            return
        self._published += 1
        self._latest = (self._published, snapshot)
        self._wake.set()

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until the last published snapshot is in the scene and sent; not for the loop.

        Returns whether it got there within ``timeout_s`` (scripts and tests use it).
        """
        target = self._published
        with self._done:
            done = self._done.wait_for(
                lambda: self._handled >= target or self._stopped, timeout=timeout_s
            )
        if done and not self._stopped:
            self._server.flush()
        return done and not self._stopped

    def stop(self) -> None:
        """Stop the worker and the viser server; idempotent. Joins both threads.

        May block for up to a few seconds in bad cases: from asyncio, run it with
        ``await asyncio.to_thread(viz.stop)``.
        """
        if self._stopped:
            return
        self._stopping.set()
        self._wake.set()
        self._worker.join(timeout=5.0)
        with self._done:
            self._stopped = True
            self._done.notify_all()
        with self._stdout_quieted():
            self._server.stop()

    def __enter__(self) -> VizServer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # ---- scene -----------------------------------------------------------------------------

    @contextlib.contextmanager
    def _stdout_quieted(self) -> Iterator[None]:
        if not self._quiet:
            yield
            return
        with contextlib.redirect_stdout(io.StringIO()):
            yield

    def _build_scene(self) -> None:
        server, length = self._server, self._length_mm
        n = self.chain.n
        server.gui.configure_theme(show_share_button=False, dark_mode=False)
        camera = server.initial_camera
        camera.fov = math.radians(45.0)
        camera.position = (1.6 * length, -1.9 * length, 1.1 * length)
        camera.look_at = (0.2 * length, 0.0, 0.45 * length)
        camera.near = 0.01 * length
        camera.far = 100.0 * length

        scene = server.scene
        scene.add_frame(
            "/base",
            axes_length=0.15 * length,
            axes_radius=0.01 * length,
            origin_radius=0.02 * length,
        )
        scene.add_grid(
            "/ground",
            width=2.4 * length,
            height=2.4 * length,
            plane="xy",
            cell_size=0.1 * length,
            section_size=0.5 * length,
            cell_color=(210, 210, 210),
            section_color=(165, 165, 165),
            fade_distance=20 * length,
        )
        self._robot = scene.add_frame("/robot", show_axes=False)
        scene.add_grid(
            "/robot/plane",
            width=2.4 * length,
            height=1.3 * length,
            plane="xz",
            position=(0.0, 0.0, 0.55 * length),
            cell_size=0.1 * length,
            section_size=0.5 * length,
            cell_color=(200, 215, 235),
            section_color=(160, 185, 220),
            fade_distance=20 * length,
            plane_color=(190, 210, 240),
            plane_opacity=0.08,
            shadow_opacity=0.0,
        )
        cylinder_v, cylinder_f = unit_cylinder()
        q0 = np.zeros(n)
        links = link_cylinders(self.chain, q0)
        radius = 0.035 * length
        self._links = scene.add_batched_meshes_simple(
            "/robot/links",
            cylinder_v,
            cylinder_f,
            batched_wxyzs=links.wxyzs,
            batched_positions=links.positions,
            batched_scales=_cylinder_scales(links.lengths, radius),
            batched_colors=_LINK_COLOURS["plant"],
            lod="off",
        )
        sphere_v, sphere_f = uv_sphere(0.05 * length)
        joints = chain_points_mm(self.chain, q0)[1:]
        self._joints = scene.add_batched_meshes_simple(
            "/robot/joints",
            sphere_v,
            sphere_f,
            batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(joints), 1)),
            batched_positions=joints,
            batched_colors=_JOINT_COLOUR,
            lod="off",
        )
        self._force = scene.add_arrows(
            "/robot/force",
            points=np.zeros((1, 2, 3)),
            colors=_FORCE_COLOUR,
            shaft_radius=0.015 * length,
            head_radius=0.035 * length,
            head_length=0.08 * length,
            visible=False,
        )
        self._setpoint = scene.add_frame("/setpoint", show_axes=False)
        ghost = link_cylinders(self.chain, q0)
        self._ghost = scene.add_batched_meshes_simple(
            "/setpoint/links",
            cylinder_v,
            cylinder_f,
            batched_wxyzs=ghost.wxyzs[1:],
            batched_positions=ghost.positions[1:],
            batched_scales=_cylinder_scales(ghost.lengths[1:], 1.3 * radius),
            batched_colors=_GHOST_COLOUR,
            opacity=0.35,
            cast_shadow=False,
            receive_shadow=False,
            lod="off",
        )
        self._sensor = scene.add_frame(
            "/sensor",
            axes_length=0.12 * length,
            axes_radius=0.007 * length,
            origin_radius=0.015 * length,
            position=tuple(chain_points_mm(self.chain, q0)[-1]),
        )
        self._status = server.gui.add_markdown("waiting for the control loop")

    # ---- worker ----------------------------------------------------------------------------

    def _run(self) -> None:
        next_at = 0.0
        last_seq = 0
        while True:
            woke = self._wake.wait(self._status_timeout())
            if self._stopping.is_set():
                return
            if not woke:  # quiet for a while: bring the text panel up to the last frame
                self._write_status()
                continue
            delay = next_at - time.monotonic()
            if delay > 0 and self._stopping.wait(delay):
                return
            self._wake.clear()
            item = self._latest
            if item is None or item[0] <= last_seq:
                continue
            last_seq, snapshot = item
            started = time.monotonic()
            next_at = started + self._period_s
            try:
                if self._render(snapshot):
                    self._rendered += 1
                else:
                    self._skipped += 1
            except Exception as exc:  # the view must never take anything down with it
                self._errors += 1
                self._warn_once(type(exc).__name__, "3D view update failed: %r", exc)
            finally:
                self._last_render_ms = 1e3 * (time.monotonic() - started)
                with self._done:
                    self._handled = last_seq
                    self._done.notify_all()

    def _warn_once(self, key: str, message: str, *args: object) -> None:
        if key not in self._warned:
            self._warned.add(key)
            _log.warning(message, *args)

    def _shape(self, snapshot: VizSnapshot) -> Shape:
        kind = disturbance_kind(snapshot.disturbance, self.assumed_disturbance)
        q: Vector | None = None
        if snapshot.q is not None:
            q = np.asarray(snapshot.q, dtype=np.float64)
            if q.shape != (self.chain.n,) or not np.all(np.isfinite(q)):
                self._warn_once(
                    "q", "snapshot q %s does not fit the %d-joint chain", q.shape, self.chain.n
                )
                q = None
        return reconstruct_shape(
            self.chain,
            snapshot.theta,
            estimate=snapshot.estimate,
            estimate_kind=snapshot.estimate_kind,
            kind=kind,
            q=q,
        )

    def _render(self, snapshot: VizSnapshot) -> bool:
        """Write one snapshot into the scene; ``False`` if it cannot be drawn (non-finite)."""
        angles = (snapshot.theta, snapshot.phi, snapshot.theta_d, snapshot.phi_d)
        if not all(math.isfinite(a) for a in angles):
            return False
        shape = self._shape(snapshot)
        links = link_cylinders(self.chain, shape.q)
        points = chain_points_mm(self.chain, shape.q)
        tip = points[-1]
        plane = plane_quat(snapshot.phi)
        force = shape.tip_force_n
        arrow_mm = 0.0 if force is None or not math.isfinite(force) else self._arrow_mm(force)
        with self._server.atomic():
            self._robot.wxyz = plane
            self._links.batched_positions = _f32(links.positions)
            self._links.batched_wxyzs = _f32(links.wxyzs)
            self._links.batched_colors = np.asarray(_LINK_COLOURS[shape.source], dtype=np.uint8)
            self._joints.batched_positions = _f32(points[1:])
            if arrow_mm != 0.0:
                self._force.points = _f32([[tip, tip + np.array([0.0, 0.0, arrow_mm])]])
            self._force.visible = arrow_mm != 0.0
            self._sensor.position = _rotate_z(tip, snapshot.phi)
            self._sensor.wxyz = quat_from_bending(snapshot.theta, snapshot.phi)
            ghost_key = (snapshot.theta_d, snapshot.phi_d)
            if ghost_key != self._ghost_key:
                self._ghost_key = ghost_key
                ghost = link_cylinders(self.chain, constant_curvature(self.chain, snapshot.theta_d))
                self._setpoint.wxyz = plane_quat(snapshot.phi_d)
                self._ghost.batched_positions = _f32(ghost.positions[1:])
                self._ghost.batched_wxyzs = _f32(ghost.wxyzs[1:])
        self._status_pending = (snapshot, shape)
        if time.monotonic() >= self._status_due:
            self._write_status()
        return True

    def _status_timeout(self) -> float | None:
        if self._status_pending is None:
            return None
        return max(0.0, self._status_due - time.monotonic())

    def _write_status(self) -> None:
        if self._status_pending is not None:
            self._status.content = _status_text(*self._status_pending)
            self._status_pending = None
            self._status_due = time.monotonic() + _STATUS_PERIOD_S

    def _arrow_mm(self, force_n: float) -> float:
        length = self._force_scale_mm_per_n * force_n
        cap = 3.0 * self._length_mm
        if abs(length) < 1e-3 * self._length_mm:
            return 0.0
        return max(-cap, min(cap, length))


def _cylinder_scales(lengths_mm: Vector, radius_mm: float) -> Vector:
    return np.column_stack(
        [np.full(len(lengths_mm), radius_mm), np.full(len(lengths_mm), radius_mm), lengths_mm]
    )


def _f32(values: object) -> npt.NDArray[np.float32]:
    return np.asarray(values, dtype=np.float32)


def _rotate_z(point: Vector, phi: float) -> Vector:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([c * point[0] - s * point[1], s * point[0] + c * point[1], point[2]])




_SOURCE_TEXT: dict[ShapeSource, str] = {
    "plant": "the plant's joint angles",
    "equilibrium": "theta and the estimate through (21)",
    "constant_curvature": "theta, constant curvature",
}


def _status_text(snapshot: VizSnapshot, shape: Shape) -> str:
    badge = "SIMULATED" if snapshot.simulated else "REAL"
    lines = [
        f"**{snapshot.state}** · {badge} · t = {snapshot.t:.1f} s",
        f"θ = {math.degrees(snapshot.theta):.1f}° (θd {math.degrees(snapshot.theta_d):.1f}°),"
        f" φ = {math.degrees(snapshot.phi):.0f}° (φd {math.degrees(snapshot.phi_d):.0f}°)",
        f"shape: {_SOURCE_TEXT[shape.source]}",
    ]
    if shape.d0 is not None:
        unit = {"tip_force": "N", "tip_moment": "N m", "gravity": "m/s²"}.get(shape.kind, "")
        lines.append(f"estimate: d0 = {shape.d0:.4g} {unit} ({shape.kind})")
    return "\n\n".join(lines)
