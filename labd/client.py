"""Clients for scripts that drive labd over HTTP and its telemetry WebSocket (``docs/api.md``).

    with LabdClient(token="...") as lab:
        with lab.armed(), lab.recording(note="step") as run:
            lab.set_setpoint(math.pi / 6)
            lab.wait_until_settled()
        lab.wait_for_figure(run["id"])

    async with AsyncLabdClient(token="...") as lab:
        async for snapshot in lab.telemetry():
            print(snapshot["t"], snapshot["theta"])

:class:`LabdClient` blocks; :class:`AsyncLabdClient` has the same methods as coroutines. Both
build their requests and read the replies with the same code (``_Calls``, the waits' trackers);
only the transport differs. They speak HTTP only and import nothing of labd's below
``labd.core``. Errors::

    LabdError
    └── LabdClientError
        ├── LabdAPIError (RuntimeError)          the daemon refused: status code and its message
        │   └── LabdAuthError (PermissionError)  401: no token or a wrong one
        ├── LabdConnectionError (ConnectionError) no daemon answering at base_url
        └── LabdStateError (RuntimeError)        waiting for something a FAULT or ESTOP prevents

``wait_*`` raise the builtin ``TimeoutError`` when time runs out.

A kept-alive connection may be closed by the daemon between requests (it closes idle ones to
make room under load). A request that loses its connection that way is sent once more, on a new
connection, when sending it twice is harmless (reads, a ``PUT``, the e-stop); any other write
raises :class:`LabdConnectionError`, since it may have been done.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import ssl
import time
from collections.abc import (
    AsyncGenerator,
    AsyncIterator,
    Callable,
    Generator,
    Iterator,
    Mapping,
)
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Generic, Self, TypeVar
from urllib.parse import quote, urlsplit, urlunsplit

import httpx

from labd.core import LabdError, certificate_fingerprint, normal_fingerprint

__all__ = [
    "FIGURE",
    "AsyncLabdClient",
    "LabdAPIError",
    "LabdAuthError",
    "LabdClient",
    "LabdClientError",
    "LabdConnectionError",
    "LabdStateError",
]

_HALTED = ("ESTOP", "FAULT")
FIGURE = "figures/panels.png"
"""The panels the daemon draws when a run ends (``labd plot``), as listed in a run's files."""

T = TypeVar("T")


class LabdClientError(LabdError):
    """Base of the client's errors."""


class LabdAPIError(LabdClientError, RuntimeError):
    """The daemon answered with an error: ``status_code`` and its ``message``.

    ``detail``: the refusal as the daemon sent it, a problem-details object (RFC 9457:
    ``type``, ``title``, ``status``, ``detail``, and ``errors`` naming each field at fault).
    """

    def __init__(self, status_code: int, message: str, detail: Any = None) -> None:
        self.status_code = status_code
        self.message = message
        self.detail = detail
        super().__init__(f"{status_code}: {message}")


class LabdAuthError(LabdAPIError, PermissionError):
    """401: the write needs ``Authorization: Bearer <token>`` (``LABD_TOKEN``)."""


class LabdConnectionError(LabdClientError, ConnectionError):
    """No daemon answered (not started, wrong address, or it went away)."""


class LabdStateError(LabdClientError, RuntimeError):
    """The daemon is in a state (``ESTOP``, ``FAULT``) that what was awaited cannot leave."""


# -- what both clients share: requests, replies, waiting ------------------------------------


@dataclass(frozen=True)
class _Call(Generic[T]):
    """One request and how to read its successful reply."""

    method: str
    path: str
    read: Callable[[httpx.Response], T]
    body: Any = None

    def reply(self, response: httpx.Response) -> T:
        """The reply read, or the daemon's refusal raised."""
        _raise_for(response)
        return self.read(response)

    @property
    def idempotent(self) -> bool:
        """Whether sending it twice does what sending it once does (the e-stop latches)."""
        return self.method in ("GET", "HEAD", "PUT") or self.path == "/api/estop"


#: The server closed or reset a kept-alive connection under the request: the daemon closes
#: idle connections to make room under load (as any server may), so the request never ran or
#: ran to a reply that was lost. httpx drops that connection; the next request opens a new one.
_CONNECTION_DROPPED = (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError)


@contextlib.contextmanager
def _transport_errors(base_url: httpx.URL) -> Iterator[None]:
    """A request that never got an answer, as a :class:`LabdConnectionError`."""
    try:
        yield
    except httpx.TransportError as exc:
        raise _connection_error(base_url, exc) from exc


def _json(response: httpx.Response) -> Any:
    return response.json()


def _state_of(response: httpx.Response) -> str:
    return str(response.json()["state"])


class _Calls:
    """The API's requests, built once for both clients."""

    @staticmethod
    def status() -> _Call[dict[str, Any]]:
        return _Call("GET", "/api/status", _json)

    @staticmethod
    def transition(path: str) -> _Call[str]:
        return _Call("POST", path, _state_of)

    @staticmethod
    def setpoint(theta_rad: float, phi_rad: float | None,
                 ramp_s: float | None) -> _Call[dict[str, Any]]:
        body: dict[str, float] = {"theta_rad": theta_rad}
        if phi_rad is not None:
            body["phi_rad"] = phi_rad
        if ramp_s is not None:
            body["ramp_s"] = ramp_s
        return _Call("PUT", "/api/setpoint", lambda r: dict(r.json()["setpoint"]), body)

    @staticmethod
    def controller(kind: str, gains: Mapping[str, float],
                   settings: Mapping[str, str] | None = None,
                   force: bool = False) -> _Call[list[str]]:
        body: dict[str, Any] = {"kind": kind, "gains": dict(gains)}
        if settings:
            body["settings"] = dict(settings)
        if force:
            body["force"] = True
        return _Call("PUT", "/api/controller",
                     lambda r: [str(w) for w in r.json().get("warnings", [])], body)

    @staticmethod
    def check_controller(kind: str, gains: Mapping[str, float],
                         settings: Mapping[str, str] | None = None) -> _Call[dict[str, Any]]:
        body = {"kind": kind, "gains": dict(gains), "settings": dict(settings or {})}
        return _Call("POST", "/api/controller/check", _json, body)

    @staticmethod
    def disturbance(kind: str, value: float, onset_s: float,
                    extra: Mapping[str, Any]) -> _Call[dict[str, Any]]:
        body = {"kind": kind, "value": value, "onset_s": onset_s, **extra}
        return _Call("PUT", "/api/sim/disturbance", lambda r: dict(r.json()["disturbance"]),
                     body)

    @staticmethod
    def start_run(note: str | None, metadata: Mapping[str, Any]) -> _Call[dict[str, Any]]:
        body: dict[str, Any] = {"metadata": dict(metadata)}
        if note is not None:
            body["note"] = note
        return _Call("POST", "/api/runs", _json, body)

    @staticmethod
    def stop_run() -> _Call[dict[str, Any]]:
        return _Call("POST", "/api/runs/current/stop", _json)

    @staticmethod
    def runs() -> _Call[list[dict[str, Any]]]:
        return _Call("GET", "/api/runs", _json)

    @staticmethod
    def run(run_id: str) -> _Call[dict[str, Any]]:
        return _Call("GET", f"/api/runs/{_segment(run_id)}", _json)

    @staticmethod
    def file(run_id: str, name: str) -> _Call[bytes]:
        return _Call("GET", f"/api/runs/{_segment(run_id)}/files/{_segment(name)}",
                     lambda r: r.content)


@dataclass
class _StateWait:
    """Waiting for a state: fed statuses (or snapshots), says when it is reached."""

    state: str
    timeout_s: float
    started: float

    def reached(self, observed: Mapping[str, Any], now: float) -> bool:
        if observed["state"] == self.state:
            return True
        _check_not_halted(observed, self.state)
        if now - self.started >= self.timeout_s:
            raise TimeoutError(
                f"labd stayed {observed['state']}, not {self.state}, for {self.timeout_s} s")
        return False


@dataclass
class _Settle:
    """Waiting for ``|theta - theta_d| <= tolerance`` to hold for ``hold_s``.

    Fed ``(theta, theta_d, state)`` observations with their times; :meth:`settled` returns the
    settle time (from ``started`` to the entry into the band for good) once it has held.
    """

    tolerance_rad: float
    hold_s: float
    timeout_s: float
    started: float
    entered: float | None = field(default=None)

    def settled(self, observed: Mapping[str, Any], theta: Any, theta_d: Any,
                now: float) -> float | None:
        _check_not_halted(observed, "RUNNING")
        inside = (isinstance(theta, float | int) and math.isfinite(theta)
                  and abs(theta - theta_d) <= self.tolerance_rad)
        if not inside:
            self.entered = None
        elif self.entered is None:
            self.entered = now
        if self.entered is not None and now - self.entered >= self.hold_s:
            return max(0.0, self.entered - self.started)
        if now - self.started >= self.timeout_s:
            raise TimeoutError(
                f"theta = {theta} did not settle within {self.tolerance_rad} rad of "
                f"theta_d = {theta_d} for {self.hold_s} s in {self.timeout_s} s")
        return None


def _figure_ready(run: Mapping[str, Any]) -> bool:
    """Whether the run's panels exist; LabdStateError if they never will."""
    if FIGURE in run.get("files", ()):
        return True
    if run.get("status") == "recording":
        raise LabdStateError(f"run {run['id']} is still recording: stop it first")
    if run.get("rows_written") == 0:
        raise LabdStateError(f"run {run['id']} has no samples: no figure is drawn")
    return False


def _telemetry_url(base_url: httpx.URL, every: int) -> str:
    parts = urlsplit(str(base_url))
    scheme = "wss" if parts.scheme == "https" else "ws"
    return urlunsplit((scheme, parts.netloc, "/ws/telemetry", f"every={int(every)}&ack=1", ""))


def _raise_for(response: httpx.Response) -> None:
    if response.is_success:
        return
    detail, message = _error_of(response)
    error = LabdAuthError if response.status_code == 401 else LabdAPIError
    raise error(response.status_code, message, detail)


def _connection_error(base_url: httpx.URL, exc: Exception) -> LabdConnectionError:
    if isinstance(exc, httpx.TimeoutException):
        return LabdConnectionError(f"labd at {base_url} did not answer: {exc}")
    return LabdConnectionError(f"no labd at {base_url}: {exc}")


def _tls_verify(base_url: str, fingerprint: str | None, ca_file: str | os.PathLike[str] | None,
                timeout_s: float) -> ssl.SSLContext | bool:
    """How an ``https`` daemon's certificate is checked, before anything is sent to it.

    ``ca_file`` (or ``$LABD_TLS_CA``): the certificate chains to it and names the host.
    ``fingerprint`` (or ``$LABD_TLS_FINGERPRINT``): the certificate is the pinned one. One
    handshake that sends nothing reads the certificate the daemon presents; if its SHA-256 is
    the pin, that certificate alone becomes the one trusted, so every later connection's
    handshake fails unless it is presented again. Neither: the system's CAs.
    """
    parts = urlsplit(base_url)
    if parts.scheme != "https":
        return True
    ca_file = ca_file or os.environ.get("LABD_TLS_CA") or None
    fingerprint = fingerprint or os.environ.get("LABD_TLS_FINGERPRINT") or None
    if ca_file:
        try:
            return ssl.create_default_context(cafile=os.fspath(ca_file))
        except (OSError, ssl.SSLError) as exc:
            raise LabdConnectionError(f"cannot use the CA file {ca_file}: {exc}") from exc
    if not fingerprint:
        return True
    try:
        pinned = normal_fingerprint(fingerprint)
    except ValueError as exc:
        raise LabdConnectionError(str(exc)) from exc
    host, port = parts.hostname or "127.0.0.1", parts.port or 443
    try:
        pem = ssl.get_server_certificate((host, port), timeout=timeout_s)
    except (OSError, ssl.SSLError) as exc:
        raise LabdConnectionError(f"no labd at {base_url}: {exc}") from exc
    der = ssl.PEM_cert_to_DER_cert(pem)
    presented = certificate_fingerprint(der)
    if presented != pinned:
        raise LabdConnectionError(
            f"labd at {base_url} presents a certificate with SHA-256 {presented}, not the "
            f"pinned {pinned}: nothing was sent to it (another server, or a new certificate: "
            "compare with the fingerprint in labd serve's banner)")
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    context.check_hostname = False  # the pin is the identity, whatever name reaches it
    context.verify_mode = ssl.CERT_REQUIRED
    context.verify_flags |= ssl.VERIFY_X509_PARTIAL_CHAIN  # a pinned leaf a CA issued
    context.load_verify_locations(cadata=der)
    return context


def _socket_headers(headers: httpx.Headers) -> dict[str, str]:
    """The telemetry WebSocket's headers: the client's name, and its token for private reads."""
    out = {"X-Labd-Client": headers["x-labd-client"]}
    if "authorization" in headers:
        out["Authorization"] = headers["authorization"]
    return out


def _socket_tls(url: str, verify: ssl.SSLContext | bool) -> dict[str, Any]:
    """``ssl=`` for a ``wss`` URL: the context the HTTP requests verify with."""
    if not url.startswith("wss:"):
        return {}
    return {"ssl": verify if isinstance(verify, ssl.SSLContext) else ssl.create_default_context()}


def _headers(token: str | None, name: str) -> dict[str, str]:
    token = token if token is not None else os.environ.get("LABD_TOKEN") or None
    headers = {"X-Labd-Client": name}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return headers


# -- the blocking client ---------------------------------------------------------------------


class LabdClient:
    """A blocking client for one daemon.

    ``base_url``: the daemon's address (``labd serve`` prints it). ``token`` authorises writes
    (the operator's) and, on a daemon reachable beyond loopback, reads (the operator's or the
    viewer's) (default: ``$LABD_TOKEN``; the e-stop needs none). ``name`` tells the daemon who
    made each change (it lands in the run's events). ``timeout_s`` bounds each request.
    For an ``https`` URL, ``tls_fingerprint`` (default ``$LABD_TLS_FINGERPRINT``) pins the
    daemon's certificate by its SHA-256 (as ``labd serve`` prints it), or ``tls_ca`` (default
    ``$LABD_TLS_CA``) is the CA file it must chain to; with a pin, the constructor makes one
    handshake to check it (:class:`LabdConnectionError` if the daemon is away or presents
    another certificate).
    ``transport`` replaces the network, e.g. an ``httpx.MockTransport`` in tests; ``poll_s``,
    ``sleep`` and ``clock`` are the waits' polling period and time source. Use it as a context
    manager, or call :meth:`close`.

    Reading theta::

        with LabdClient() as lab:
            theta = lab.status()["measurement"]["theta_rad"]

    Every method raises :class:`LabdConnectionError` when no daemon answers and
    :class:`LabdAPIError` (:class:`LabdAuthError` for a missing or wrong token) when it refuses.
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        token: str | None = None,
        *,
        name: str = "labd.client",
        timeout_s: float = 10.0,
        transport: httpx.BaseTransport | None = None,
        poll_s: float = 0.05,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
        tls_fingerprint: str | None = None,
        tls_ca: str | os.PathLike[str] | None = None,
    ) -> None:
        self._tls = _tls_verify(base_url, tls_fingerprint, tls_ca, timeout_s) \
            if transport is None else True
        self._http = httpx.Client(base_url=base_url, headers=_headers(token, name),
                                  timeout=timeout_s, transport=transport, verify=self._tls)
        self.poll_s = poll_s
        self._sleep = sleep
        self._clock = clock

    @property
    def base_url(self) -> str:
        """The daemon's address."""
        return str(self._http.base_url)

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def __enter__(self) -> Self:
        """The client itself; leaving the block closes it."""
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close the connection pool."""
        self.close()

    # -- status and safety -----------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """``GET /api/status``: everything the dashboard shows, as one dict.

        Its main keys: ``state`` (see :meth:`state`); ``measurement`` (``theta_rad``,
        ``theta_dot``, ``phi_rad``: the latest estimate from the tracker or the plant, None
        before the first tick); ``setpoint`` (``theta_rad``, ``phi_rad``, ``ramp_s``,
        ``warnings``); ``controller`` (``kind``, ``gains``, ``settings``, ``warnings``);
        ``command`` (``u`` [N m], ``pressures_bar``, ``voltages_v``: what the board is told);
        ``fault`` (the latched reason, or None) and ``faults`` (the last 20, with ``t``);
        ``recording`` (the run being recorded, or None); ``timing`` (the loop's period error,
        compute time and latency percentiles, ticks, overruns); ``profile``, ``tier``,
        ``simulated``, ``estop_url``, ``version`` and ``commit``. docs/api.md lists the rest.
        """
        return self._do(_Calls.status())

    def state(self) -> str:
        """The safety state: ``IDLE``, ``ARMED``, ``RUNNING``, ``ESTOP`` or ``FAULT``.

        Only ``RUNNING`` actuates; in every other state the chambers are vented.
        """
        return str(self.status()["state"])

    def arm(self) -> str:
        """IDLE -> ARMED (RUNNING follows within a few ticks); returns the new state.

        Needs the token. :class:`LabdAPIError` 409 from any state but IDLE (after an e-stop,
        :meth:`reset_estop` first; after a fault, :meth:`disarm`). Follow it with
        :meth:`wait_for_state` ``("RUNNING")``, or use :meth:`armed`.
        """
        return self._do(_Calls.transition("/api/arm"))

    def disarm(self) -> str:
        """Back to IDLE, chambers vented; returns the new state (``"IDLE"``).

        Needs the token; clears a FAULT too. 409 when already IDLE or latched in ESTOP.
        """
        return self._do(_Calls.transition("/api/disarm"))

    def estop(self) -> str:
        """E-stop: vent now and latch ESTOP, from any state; returns ``"ESTOP"``.

        Needs no token. Goes through the API; ``labd estop`` on the daemon's machine also has
        the control process's own socket and port, which do not depend on the API.
        """
        return self._do(_Calls.transition("/api/estop"))

    def reset_estop(self) -> str:
        """Clear a latched e-stop: ESTOP -> IDLE; returns the new state (arm again to actuate).

        Needs the token; 409 when the daemon is not in ESTOP.
        """
        return self._do(_Calls.transition("/api/estop/reset"))

    @contextlib.contextmanager
    def armed(self, timeout_s: float = 5.0) -> Iterator[None]:
        """Arm, wait for RUNNING; on leaving the block (even by an exception) disarm: vented.

        Disarming is skipped when the daemon is already IDLE or ESTOP (nothing to vent).
        """
        self.arm()
        try:
            self.wait_for_state("RUNNING", timeout_s=timeout_s)
            yield
        finally:
            if self.state() not in ("IDLE", "ESTOP"):
                self.disarm()

    # -- control -----------------------------------------------------------------------------

    def set_setpoint(
        self, theta_rad: float, phi_rad: float | None = None, ramp_s: float | None = None
    ) -> dict[str, Any]:
        """Set the bending setpoint (``PUT /api/setpoint``); returns the one the daemon holds.

        ``theta_rad``: the bending angle [rad], within the profile's safe envelope;
        ``phi_rad``: the bending plane [rad] (None: unchanged); ``ramp_s``: reach it along a
        ramp this long [s] (None or 0: at once). Needs the token. :class:`LabdAPIError` 422
        names the field when a value is out of range or outside the envelope (nothing
        changes). Warnings about a reachable but risky setpoint are in
        ``status()["setpoint"]["warnings"]``.
        """
        return self._do(_Calls.setpoint(theta_rad, phi_rad, ramp_s))

    def set_controller(self, kind: str, settings: Mapping[str, str] | None = None, /, *,
                       force: bool = False, **gains: float) -> list[str]:
        """Switch to law ``kind`` with gains by the paper's names; returns stability warnings.

        ``compact`` (law (29)): ``kv, kp, km, alpha, n, gamma``; ``energy_shaping``
        ((10)+(26), simulated plants only): ``kv, kp, km, alpha, gamma``; ``pid``: ``Kp, Kv,
        Ki``; ``open_loop``: ``p0, p1, p2`` [bar] per chamber (a chamber left out is vented).
        Needs the token; :class:`LabdAPIError` 422 names a missing or unknown gain or a value
        out of range (nothing changes). The change applies between ticks; while RUNNING the
        new law starts from the measured state.
        While RUNNING, gains the daemon's linearised loop calls unstable are refused
        (:class:`LabdAPIError` 409 with the verdict; nothing changes) unless ``force=True``;
        when IDLE or ARMED they apply and the verdict is among the warnings.
        ``settings`` (positional): choices that are not gains, e.g.
        ``set_controller("compact", {"estimate_start": "zero"}, kv=1e-3, ...)`` (where xi
        starts: ``"bumpless"``, the default, or ``"zero"``).
        """
        return self._do(_Calls.controller(kind, gains, settings, force))

    def check_controller(self, kind: str, settings: Mapping[str, str] | None = None, /,
                         **gains: float) -> dict[str, Any]:
        """What :meth:`set_controller` would say of these gains now, changing nothing.

        Returns ``warnings``, ``verdict`` (the linearised loop's words when it calls the loop
        unstable, else ``None``), ``stable``, ``refused`` (whether :meth:`set_controller`
        would be refused in the daemon's ``state`` now). Needs the token.
        """
        return self._do(_Calls.check_controller(kind, gains, settings))

    def set_disturbance(
        self, kind: str, value: float = 0.0, onset_s: float = 0.0, **extra: Any
    ) -> dict[str, Any]:
        """Set the simulated plant's disturbance (simulated profiles only, else 409).

        ``kind``: ``tip_force`` [N], ``tip_moment`` [N m], ``gravity`` [m/s^2] or ``none``,
        acting ``onset_s`` from now; ``extra`` (e.g. ``mounting="down"``) is passed on.
        Needs the token. Returns the disturbance as the daemon set it.
        """
        return self._do(_Calls.disturbance(kind, value, onset_s, extra))

    # -- waiting -----------------------------------------------------------------------------

    def wait_for_state(self, state: str, timeout_s: float = 5.0) -> None:
        """Poll until the daemon is in ``state``; ``TimeoutError`` after ``timeout_s``.

        Raises :class:`LabdStateError` if it latches ``ESTOP`` or ``FAULT`` while waiting for
        another state.
        """
        wait = _StateWait(state, timeout_s, self._clock())
        while not wait.reached(self.status(), self._clock()):
            self._sleep(self.poll_s)

    def wait_until_settled(
        self, tolerance_rad: float = 0.01, hold_s: float = 0.5, timeout_s: float = 30.0
    ) -> float:
        """Poll until ``|theta - theta_d| <= tolerance_rad`` has held for ``hold_s``.

        Returns the settle time [s]: from this call to the moment theta entered the band for
        good (0 if it was already there). ``TimeoutError`` after ``timeout_s``;
        :class:`LabdStateError` if the daemon is (or falls) in ``ESTOP`` or ``FAULT``.
        Times are this machine's, sampled every ``poll_s``: resolution about one poll
        (:meth:`AsyncLabdClient.wait_until_settled` follows every tick instead).
        """
        settle = _Settle(tolerance_rad, hold_s, timeout_s, self._clock())
        while True:
            status = self.status()
            done = settle.settled(status, status["measurement"]["theta_rad"],
                                  status["setpoint"]["theta_rad"], self._clock())
            if done is not None:
                return done
            self._sleep(self.poll_s)

    def telemetry(self, every: int = 1) -> Generator[dict[str, Any], None, None]:
        """Every tick's snapshot (or every ``every``-th) as the daemon publishes it, until closed.

        A generator over ``/ws/telemetry``: break out of the loop to unsubscribe. A client
        that reads slower than the loop loses the oldest snapshots (the ``tick`` field shows it).
        """
        import websockets.exceptions  # here: only telemetry pays for loading it
        import websockets.sync.client

        url = _telemetry_url(self._http.base_url, every)
        try:
            connection = websockets.sync.client.connect(
                url, additional_headers=_socket_headers(self._http.headers),
                compression=None, open_timeout=10, **_socket_tls(url, self._tls))
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            raise LabdConnectionError(f"no labd telemetry at {url}: {exc}") from exc
        with connection:
            try:
                for message in connection:
                    yield json.loads(message)
            except websockets.exceptions.ConnectionClosedError as exc:
                raise LabdConnectionError(f"labd closed the telemetry: {exc}") from exc

    def wait_for_figure(self, run_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
        """Wait until a finished run's panels (``figures/panels.png``) exist; returns the run.

        The daemon draws them in the background after :meth:`stop_run` (a few seconds for a
        long run). :class:`LabdStateError` if the run has no samples or is still recording.
        """
        deadline = self._clock() + timeout_s
        while True:
            run = self.run(run_id)
            if _figure_ready(run):
                return run
            if self._clock() >= deadline:
                raise TimeoutError(f"run {run_id} has no {FIGURE} after {timeout_s} s")
            self._sleep(self.poll_s)

    # -- runs --------------------------------------------------------------------------------

    def start_run(self, note: str | None = None, **metadata: Any) -> dict[str, Any]:
        """Start recording a run; returns it (``id``, ``status``, ``started_at``, ...).

        ``note``: a line for the run list; ``metadata``: free (JSON values, at most 64 KiB),
        stored in the run's ``metadata.json``. Needs the token; 409 if a run is already
        recording. Prefer :meth:`recording`, which stops it however the block ends.
        """
        return self._do(_Calls.start_run(note, metadata))

    def stop_run(self, *, wait_for_figure_s: float | None = None) -> dict[str, Any]:
        """Stop the recording in progress; returns the finished run.

        With ``wait_for_figure_s``, also wait (that long at most) for its panels and return
        the run as listed then (with ``figures/panels.png`` among its files).
        """
        run = self._do(_Calls.stop_run())
        if wait_for_figure_s is not None and run.get("rows_written"):
            return self.wait_for_figure(run["id"], timeout_s=wait_for_figure_s)
        return run

    @contextlib.contextmanager
    def recording(self, note: str | None = None, **metadata: Any) -> Iterator[dict[str, Any]]:
        """Record a run for the block: started on entry, stopped on exit, even by an exception.

        Yields the run as started; on exit the dict is updated with the finished run
        (``status``, ``rows_written``, ...).
        """
        run = self.start_run(note, **metadata)
        try:
            yield run
        finally:
            run.update(self.stop_run())

    def runs(self) -> list[dict[str, Any]]:
        """Every recorded run, as the daemon lists them (newest first).

        Each: ``id``, ``status`` (``recording``, ``stopped``, ...), ``rows_written``,
        ``note``, ``started_at``, ``files``.
        """
        return self._do(_Calls.runs())

    def run(self, run_id: str) -> dict[str, Any]:
        """One run: status, metadata, rows, files; :class:`LabdAPIError` 404 if none has that id."""
        return self._do(_Calls.run(run_id))

    def file(self, run_id: str, name: str) -> bytes:
        """A file of a run, as stored (``samples.csv``, ``events.jsonl``, ``figures/...``).

        ``name`` is one of the run's ``files``; 404 otherwise.
        """
        return self._do(_Calls.file(run_id, name))

    def samples(self, run_id: str) -> list[dict[str, float]]:
        """The run's samples, one dict a row, numeric columns as floats.

        Empty cells (``None``) become NaN; text columns (``state``, ``controller``,
        ``estimate_kind``, ``disturbance``, ``fault``) are left out: read them with
        ``file(run_id, "samples.csv")``. A partial last line (a run still being written, or a
        crash) is dropped.
        """
        return _parse_samples(self.file(run_id, "samples.csv"))

    def events(self, run_id: str) -> list[dict[str, Any]]:
        """The run's events (``t``, ``kind``, ``detail``, ``client``), oldest first."""
        return _parse_events(self.file(run_id, "events.jsonl"))

    # -- plumbing ----------------------------------------------------------------------------

    def _do(self, call: _Call[T]) -> T:
        with _transport_errors(self._http.base_url):
            try:
                response = self._http.request(call.method, call.path, json=call.body)
            except _CONNECTION_DROPPED:
                if not call.idempotent:  # it may have run: the caller decides
                    raise
                response = self._http.request(call.method, call.path, json=call.body)
        return call.reply(response)


# -- the asyncio client ----------------------------------------------------------------------


class AsyncLabdClient:
    """The asyncio twin of :class:`LabdClient`: the same methods, awaited.

    ``wait_until_settled`` and ``wait_for_state`` follow the telemetry (every tick) instead of
    polling. The arguments are :class:`LabdClient`'s (``transport`` an
    ``httpx.AsyncBaseTransport``; a pinned certificate is checked by one blocking handshake
    in the constructor); so are the errors. Use ``async with``, or await
    :meth:`close`.
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        token: str | None = None,
        *,
        name: str = "labd.client",
        timeout_s: float = 10.0,
        transport: httpx.AsyncBaseTransport | None = None,
        poll_s: float = 0.05,
        tls_fingerprint: str | None = None,
        tls_ca: str | os.PathLike[str] | None = None,
    ) -> None:
        self._tls = _tls_verify(base_url, tls_fingerprint, tls_ca, timeout_s) \
            if transport is None else True
        self._http = httpx.AsyncClient(base_url=base_url, headers=_headers(token, name),
                                       timeout=timeout_s, transport=transport, verify=self._tls)
        self.poll_s = poll_s
        self._closing = False
        self._in_flight = 0
        self._none_in_flight: Any = None  # an asyncio.Event, made by close() when it must wait

    @property
    def base_url(self) -> str:
        """The daemon's address."""
        return str(self._http.base_url)

    async def close(self) -> None:
        """Close the connection pool, once the requests in flight have their answers.

        Each request is bounded by ``timeout_s``. Closing the pool under a request that is
        still connecting would leave that connection's socket open behind it.
        """
        import asyncio

        self._closing = True
        if self._in_flight:
            if self._none_in_flight is None:
                self._none_in_flight = asyncio.Event()
            await self._none_in_flight.wait()
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        """The client itself; leaving the block closes it."""
        return self

    async def __aexit__(
        self, kind: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close the connection pool."""
        await self.close()

    async def status(self) -> dict[str, Any]:
        """``GET /api/status``: the daemon's status (keys as in :meth:`LabdClient.status`)."""
        return await self._do(_Calls.status())

    async def state(self) -> str:
        """The safety state: ``IDLE``, ``ARMED``, ``RUNNING``, ``ESTOP`` or ``FAULT``."""
        return str((await self.status())["state"])

    async def arm(self) -> str:
        """IDLE -> ARMED (RUNNING follows); returns the new state (see :meth:`LabdClient.arm`)."""
        return await self._do(_Calls.transition("/api/arm"))

    async def disarm(self) -> str:
        """Back to IDLE, chambers vented; returns the new state (clears a FAULT too)."""
        return await self._do(_Calls.transition("/api/disarm"))

    async def estop(self) -> str:
        """E-stop: vent now and latch ESTOP, from any state (needs no token)."""
        return await self._do(_Calls.transition("/api/estop"))

    async def reset_estop(self) -> str:
        """Clear a latched e-stop: ESTOP -> IDLE (arm again to actuate); needs the token."""
        return await self._do(_Calls.transition("/api/estop/reset"))

    @contextlib.asynccontextmanager
    async def armed(self, timeout_s: float = 5.0) -> AsyncIterator[None]:
        """Arm, wait for RUNNING; disarm (vent) on leaving the block, even by an exception."""
        await self.arm()
        try:
            await self.wait_for_state("RUNNING", timeout_s=timeout_s)
            yield
        finally:
            if await self.state() not in ("IDLE", "ESTOP"):
                await self.disarm()

    async def set_setpoint(
        self, theta_rad: float, phi_rad: float | None = None, ramp_s: float | None = None
    ) -> dict[str, Any]:
        """Set the bending setpoint [rad]; returns it (see :meth:`LabdClient.set_setpoint`)."""
        return await self._do(_Calls.setpoint(theta_rad, phi_rad, ramp_s))

    async def set_controller(self, kind: str, settings: Mapping[str, str] | None = None, /, *,
                             force: bool = False, **gains: float) -> list[str]:
        """Switch law or gains (see :meth:`LabdClient.set_controller`); returns warnings."""
        return await self._do(_Calls.controller(kind, gains, settings, force))

    async def check_controller(self, kind: str, settings: Mapping[str, str] | None = None, /,
                               **gains: float) -> dict[str, Any]:
        """The verdict on gains, changing nothing (see :meth:`LabdClient.check_controller`)."""
        return await self._do(_Calls.check_controller(kind, gains, settings))

    async def set_disturbance(
        self, kind: str, value: float = 0.0, onset_s: float = 0.0, **extra: Any
    ) -> dict[str, Any]:
        """The simulated plant's disturbance (see :meth:`LabdClient.set_disturbance`)."""
        return await self._do(_Calls.disturbance(kind, value, onset_s, extra))

    async def telemetry(self, every: int = 1) -> AsyncGenerator[dict[str, Any], None]:
        """``async for snapshot in lab.telemetry()``: every tick's snapshot, as published.

        Break out of the loop to unsubscribe. Each snapshot is acknowledged once the loop's
        body is done with it, and the daemon sends the latest tick then, never a backlog: a
        reader slower than the loop gets fresh snapshots, with ``skipped`` saying how many
        ticks it missed since the one before.
        """
        import websockets.asyncio.client  # here: only telemetry pays for loading it
        import websockets.exceptions

        if self._closing:
            raise RuntimeError("this AsyncLabdClient is closed: make a new one")
        url = _telemetry_url(self._http.base_url, every)
        try:
            connection = await websockets.asyncio.client.connect(
                url, additional_headers=_socket_headers(self._http.headers),
                compression=None, open_timeout=10, **_socket_tls(url, self._tls))
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            raise LabdConnectionError(f"no labd telemetry at {url}: {exc}") from exc
        try:
            async with connection:
                try:
                    async for message in connection:
                        snapshot = json.loads(message)
                        yield snapshot
                        with contextlib.suppress(websockets.exceptions.ConnectionClosedOK):
                            await connection.send(json.dumps({"ack": snapshot.get("tick")}))
                except websockets.exceptions.ConnectionClosedError as exc:
                    raise LabdConnectionError(f"labd closed the telemetry: {exc}") from exc
        finally:
            # A closing handshake cut short (the caller's task cancelled, its event loop
            # ending) must not leave the socket open behind it.
            transport = connection.transport
            if transport is not None and not transport.is_closing():
                transport.abort()

    async def wait_for_state(self, state: str, timeout_s: float = 5.0) -> None:
        """Until the daemon is in ``state`` (tick by tick); ``TimeoutError``, ``LabdStateError``."""
        import asyncio  # here: the blocking client's scripts (and labd status) never load it

        loop = asyncio.get_running_loop()
        wait = _StateWait(state, timeout_s, loop.time())
        if wait.reached(await self.status(), loop.time()):
            return
        async with asyncio.timeout(timeout_s + 1.0):  # ticks stop coming only if labd hangs
            async with contextlib.aclosing(self.telemetry()) as ticks:
                async for snapshot in ticks:
                    if wait.reached(snapshot, loop.time()):
                        return
        raise LabdConnectionError("labd closed the telemetry while waiting")

    async def wait_until_settled(
        self, tolerance_rad: float = 0.01, hold_s: float = 0.5, timeout_s: float = 30.0
    ) -> float:
        """Until ``|theta - theta_d| <= tolerance_rad`` has held for ``hold_s``, tick by tick.

        Returns the settle time [s, the daemon's clock] from the first tick seen to theta's
        entry into the band for good; ``TimeoutError`` after ``timeout_s``;
        :class:`LabdStateError` on ``ESTOP`` or ``FAULT``.
        """
        import asyncio

        settle: _Settle | None = None
        async with asyncio.timeout(timeout_s + 1.0):
            async with contextlib.aclosing(self.telemetry()) as ticks:
                async for snapshot in ticks:
                    if settle is None:
                        settle = _Settle(tolerance_rad, hold_s, timeout_s, snapshot["t"])
                    done = settle.settled(snapshot, snapshot["theta"], snapshot["theta_d"],
                                          snapshot["t"])
                    if done is not None:
                        return done
        raise LabdConnectionError("labd closed the telemetry while waiting")

    async def wait_for_figure(self, run_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
        """Until a finished run's panels exist (see :meth:`LabdClient.wait_for_figure`)."""
        import asyncio

        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            run = await self.run(run_id)
            if _figure_ready(run):
                return run
            if loop.time() >= deadline:
                raise TimeoutError(f"run {run_id} has no {FIGURE} after {timeout_s} s")
            await asyncio.sleep(self.poll_s)

    async def start_run(self, note: str | None = None, **metadata: Any) -> dict[str, Any]:
        """Start recording a run; returns it (see :meth:`LabdClient.start_run`)."""
        return await self._do(_Calls.start_run(note, metadata))

    async def stop_run(self, *, wait_for_figure_s: float | None = None) -> dict[str, Any]:
        """Stop the recording; optionally wait for its panels (see LabdClient.stop_run)."""
        run = await self._do(_Calls.stop_run())
        if wait_for_figure_s is not None and run.get("rows_written"):
            return await self.wait_for_figure(run["id"], timeout_s=wait_for_figure_s)
        return run

    @contextlib.asynccontextmanager
    async def recording(self, note: str | None = None,
                        **metadata: Any) -> AsyncIterator[dict[str, Any]]:
        """Record a run for the block; stopped on exit, even by an exception."""
        run = await self.start_run(note, **metadata)
        try:
            yield run
        finally:
            run.update(await self.stop_run())

    async def runs(self) -> list[dict[str, Any]]:
        """Every recorded run, newest first (see :meth:`LabdClient.runs`)."""
        return await self._do(_Calls.runs())

    async def run(self, run_id: str) -> dict[str, Any]:
        """One run: status, metadata, rows, files."""
        return await self._do(_Calls.run(run_id))

    async def file(self, run_id: str, name: str) -> bytes:
        """A file of a run, as stored (one of the run's ``files``)."""
        return await self._do(_Calls.file(run_id, name))

    async def samples(self, run_id: str) -> list[dict[str, float]]:
        """The run's samples (see :meth:`LabdClient.samples`)."""
        return _parse_samples(await self.file(run_id, "samples.csv"))

    async def events(self, run_id: str) -> list[dict[str, Any]]:
        """The run's events, oldest first."""
        return _parse_events(await self.file(run_id, "events.jsonl"))

    async def _do(self, call: _Call[T]) -> T:
        if self._closing:
            raise RuntimeError("this AsyncLabdClient is closed: make a new one")
        self._in_flight += 1
        try:
            with _transport_errors(self._http.base_url):
                try:
                    response = await self._http.request(call.method, call.path, json=call.body)
                except _CONNECTION_DROPPED:
                    if not call.idempotent:  # it may have run: the caller decides
                        raise
                    response = await self._http.request(call.method, call.path, json=call.body)
        finally:
            self._in_flight -= 1
            if not self._in_flight and self._none_in_flight is not None:
                self._none_in_flight.set()
        return call.reply(response)


# -- replies -----------------------------------------------------------------------------


_TEXT_COLUMNS = frozenset({"state", "controller", "estimate_kind", "disturbance", "fault"})


def _parse_samples(content: bytes) -> list[dict[str, float]]:
    """``samples.csv`` as dicts of floats (text columns left out, a partial last line dropped)."""
    text = content.decode()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return []
    header, body = rows[0], [r for r in rows[1:] if len(r) == len(rows[0])]
    numeric = [i for i, name in enumerate(header) if name not in _TEXT_COLUMNS]
    return [{header[i]: _float(row[i]) for i in numeric} for row in body]


def _parse_events(content: bytes) -> list[dict[str, Any]]:
    """``events.jsonl`` as dicts (a partial or unreadable line skipped)."""
    events = []
    for line in content.decode().splitlines(keepends=True):
        if line.endswith("\n"):
            try:
                events.append(json.loads(line))
            except ValueError:
                continue
    return events


def _check_not_halted(status: Mapping[str, Any], awaited: str) -> None:
    state = status["state"]
    if state in _HALTED and awaited != state:
        reason = status.get("fault")
        why = f" ({reason})" if reason else ""
        raise LabdStateError(f"labd is {state}{why}; waiting for {awaited} is pointless")


def _float(cell: str) -> float:
    try:
        return float(cell) if cell else math.nan
    except ValueError:
        return math.nan


def _segment(value: str) -> str:
    """A path segment, percent-encoded so an id can never climb out of its route."""
    return quote(value, safe="")


def _error_of(response: httpx.Response) -> tuple[Any, str]:
    """The daemon's error ``detail`` and a one-line message from it."""
    try:
        body = response.json()
    except ValueError:
        return None, response.text.strip() or response.reason_phrase
    if isinstance(body, dict) and response.headers.get("content-type", "").startswith(
            "application/problem+json"):  # every refusal of the API: the whole problem
        return body, str(body.get("detail") or body.get("title") or response.reason_phrase)
    detail = body.get("detail", body) if isinstance(body, dict) else body
    return detail, _describe(detail) or response.reason_phrase


def _describe(detail: Any) -> str:
    if isinstance(detail, str):
        return detail
    if isinstance(detail, dict):
        field, message = detail.get("field"), detail.get("message") or detail.get("msg")
        if message is not None:
            return f"{field}: {message}" if field else str(message)
        return json.dumps(detail)
    if isinstance(detail, list):  # FastAPI's default 422 body
        parts = []
        for item in detail:
            if isinstance(item, dict) and "msg" in item:
                loc = ".".join(str(p) for p in item.get("loc", ()) if p != "body")
                parts.append(f"{loc}: {item['msg']}" if loc else str(item["msg"]))
            else:
                parts.append(str(item))
        return "; ".join(parts)
    return "" if detail is None else str(detail)
