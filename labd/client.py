"""A small client for scripts that drive labd over HTTP (``docs/api.md``).

    with LabdClient(token="...") as lab:
        lab.arm()
        lab.wait_for_state("RUNNING")
        lab.set_setpoint(math.pi / 6)
        lab.wait_until_settled()

It speaks HTTP only and imports nothing of labd's below ``labd.core``. Errors::

    LabdError
    └── LabdClientError
        ├── LabdAPIError (RuntimeError)          the daemon refused: status code and its message
        │   └── LabdAuthError (PermissionError)  401: no token or a wrong one
        ├── LabdConnectionError (ConnectionError) no daemon answering at base_url
        └── LabdStateError (RuntimeError)        waiting for something a FAULT or ESTOP prevents

``wait_*`` raise the builtin ``TimeoutError`` when time runs out.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from types import TracebackType
from typing import Any, Self
from urllib.parse import quote

import httpx

from labd.core import LabdError

__all__ = [
    "LabdAPIError",
    "LabdAuthError",
    "LabdClient",
    "LabdClientError",
    "LabdConnectionError",
    "LabdStateError",
]

_HALTED = ("ESTOP", "FAULT")


class LabdClientError(LabdError):
    """Base of the client's errors."""


class LabdAPIError(LabdClientError, RuntimeError):
    """The daemon answered with an error: ``status_code`` and its ``message``."""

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


class LabdClient:
    """A blocking client for one daemon.

    ``token`` authorises writes (default: ``$LABD_TOKEN``); ``name`` tells the daemon who made
    each change (it lands in the run's events). ``transport`` replaces the network, e.g. an
    ``httpx.MockTransport`` in tests. Use it as a context manager, or call :meth:`close`.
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
    ) -> None:
        token = token if token is not None else os.environ.get("LABD_TOKEN") or None
        headers = {"X-Labd-Client": name}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._http = httpx.Client(
            base_url=base_url, headers=headers, timeout=timeout_s, transport=transport,
        )
        self.poll_s = poll_s
        self._sleep = sleep
        self._clock = clock

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- status and safety -----------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """``GET /api/status``: state, setpoint, measurement, command, timing, faults, ..."""
        reply: dict[str, Any] = self._request("GET", "/api/status").json()
        return reply

    def state(self) -> str:
        """The safety state: ``IDLE``, ``ARMED``, ``RUNNING``, ``ESTOP`` or ``FAULT``."""
        return str(self.status()["state"])

    def arm(self) -> str:
        """IDLE -> ARMED (RUNNING follows within a few ticks); returns the new state."""
        return self._transition("/api/arm")

    def disarm(self) -> str:
        """Back to IDLE, chambers vented."""
        return self._transition("/api/disarm")

    def estop(self) -> str:
        """E-stop: vent now and latch (needs no token)."""
        return self._transition("/api/estop")

    def reset_estop(self) -> str:
        """ESTOP -> IDLE (arm again to actuate)."""
        return self._transition("/api/estop/reset")

    # -- control -----------------------------------------------------------------------------

    def set_setpoint(
        self, theta_rad: float, phi_rad: float | None = None, ramp_s: float | None = None
    ) -> dict[str, Any]:
        """``PUT /api/setpoint``; returns the setpoint the daemon now holds."""
        body: dict[str, float] = {"theta_rad": theta_rad}
        if phi_rad is not None:
            body["phi_rad"] = phi_rad
        if ramp_s is not None:
            body["ramp_s"] = ramp_s
        reply = self._request("PUT", "/api/setpoint", json=body).json()
        return dict(reply["setpoint"])

    def set_controller(self, kind: str, **gains: float) -> list[str]:
        """Switch to law ``kind`` with gains by the paper's names; returns stability warnings.

        ``compact``: ``kv, kp, km, alpha, n, gamma``; ``energy_shaping``: ``kv, kp, km,
        alpha, gamma``; ``pid``: ``Kp, Kv, Ki``.
        """
        reply = self._request("PUT", "/api/controller", json={"kind": kind, "gains": gains})
        return [str(w) for w in reply.json().get("warnings", [])]

    def set_disturbance(
        self, kind: str, value: float, onset_s: float = 0.0, **extra: Any
    ) -> dict[str, Any]:
        """Set the simulated plant's disturbance (simulated profiles only, else 409).

        ``kind``: ``tip_force`` [N], ``tip_moment`` [N m], ``gravity`` [m/s^2] or ``none``,
        acting ``onset_s`` from now; ``extra`` (e.g. ``mounting="down"``) is passed on.
        """
        body = {"kind": kind, "value": value, "onset_s": onset_s, **extra}
        reply = self._request("PUT", "/api/sim/disturbance", json=body).json()
        return dict(reply["disturbance"])

    # -- waiting -----------------------------------------------------------------------------

    def wait_for_state(self, state: str, timeout_s: float = 5.0) -> None:
        """Poll until the daemon is in ``state``; ``TimeoutError`` after ``timeout_s``.

        Raises :class:`LabdStateError` if it latches ``ESTOP`` or ``FAULT`` while waiting for
        another state.
        """
        deadline = self._clock() + timeout_s
        while True:
            status = self.status()
            if status["state"] == state:
                return
            self._check_not_halted(status, state)
            if self._clock() >= deadline:
                raise TimeoutError(
                    f"labd stayed {status['state']}, not {state}, for {timeout_s} s"
                )
            self._sleep(self.poll_s)

    def wait_until_settled(
        self, tolerance_rad: float = 0.01, hold_s: float = 0.5, timeout_s: float = 30.0
    ) -> float:
        """Poll until ``|theta - theta_d| <= tolerance_rad`` has held for ``hold_s``.

        Returns the settle time [s]: from this call to the moment theta entered the band for
        good (0 if it was already there). ``TimeoutError`` after ``timeout_s``;
        :class:`LabdStateError` if the daemon is (or falls) in ``ESTOP`` or ``FAULT``.
        Times are this machine's, sampled every ``poll_s``: resolution about one poll.
        """
        start = self._clock()
        entered: float | None = None
        while True:
            status = self.status()
            now = self._clock()
            self._check_not_halted(status, "RUNNING")
            theta = status["measurement"]["theta_rad"]
            theta_d = status["setpoint"]["theta_rad"]
            inside = (
                theta is not None and math.isfinite(theta)
                and abs(theta - theta_d) <= tolerance_rad
            )
            if not inside:
                entered = None
            elif entered is None:
                entered = now
            if entered is not None and now - entered >= hold_s:
                return entered - start
            if now - start >= timeout_s:
                raise TimeoutError(
                    f"theta = {theta} did not settle within {tolerance_rad} rad of "
                    f"theta_d = {theta_d} for {hold_s} s in {timeout_s} s"
                )
            self._sleep(self.poll_s)

    # -- runs --------------------------------------------------------------------------------

    def start_run(self, note: str | None = None, **metadata: Any) -> dict[str, Any]:
        """Start recording; ``metadata`` is free (JSON values). Returns the run."""
        body: dict[str, Any] = {"metadata": metadata}
        if note is not None:
            body["note"] = note
        reply: dict[str, Any] = self._request("POST", "/api/runs", json=body).json()
        return reply

    def stop_run(self) -> dict[str, Any]:
        """Stop the recording in progress; returns the finished run."""
        reply: dict[str, Any] = self._request("POST", "/api/runs/current/stop").json()
        return reply

    def runs(self) -> list[dict[str, Any]]:
        """Every recorded run, as the daemon lists them."""
        reply: list[dict[str, Any]] = self._request("GET", "/api/runs").json()
        return reply

    def run(self, run_id: str) -> dict[str, Any]:
        """One run: status, metadata, rows, files."""
        reply: dict[str, Any] = self._request("GET", f"/api/runs/{_segment(run_id)}").json()
        return reply

    def file(self, run_id: str, name: str) -> bytes:
        """A file of a run, as stored (``samples.csv``, ``events.jsonl``, ...)."""
        path = f"/api/runs/{_segment(run_id)}/files/{_segment(name)}"
        return self._request("GET", path).content

    def samples(self, run_id: str) -> list[dict[str, float]]:
        """The run's samples, one dict a row, numeric columns as floats.

        Empty cells (``None``) become NaN; text columns (``state``, ``controller``,
        ``estimate_kind``, ``disturbance``, ``fault``) are left out: read them with
        ``file(run_id, "samples.csv")``. A partial last line (a run still being written, or a
        crash) is dropped.
        """
        text = self.file(run_id, "samples.csv").decode()
        if text and not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]
        rows = list(csv.reader(io.StringIO(text)))
        if not rows:
            return []
        header, body = rows[0], [r for r in rows[1:] if len(r) == len(rows[0])]
        numeric = [i for i, name in enumerate(header) if name not in _TEXT_COLUMNS]
        return [{header[i]: _float(row[i]) for i in numeric} for row in body]

    def events(self, run_id: str) -> list[dict[str, Any]]:
        """The run's events (``t``, ``kind``, ``detail``, ``client``), oldest first."""
        events = []
        for line in self.file(run_id, "events.jsonl").decode().splitlines(keepends=True):
            if line.endswith("\n"):
                try:
                    events.append(json.loads(line))
                except ValueError:
                    continue
        return events

    # -- plumbing ----------------------------------------------------------------------------

    def _transition(self, path: str) -> str:
        return str(self._request("POST", path).json()["state"])

    def _check_not_halted(self, status: Mapping[str, Any], awaited: str) -> None:
        state = status["state"]
        if state in _HALTED and awaited != state:
            reason = status.get("fault")
            why = f" ({reason})" if reason else ""
            raise LabdStateError(f"labd is {state}{why}; waiting for {awaited} is pointless")

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TimeoutException as exc:
            raise LabdConnectionError(f"labd at {self._http.base_url} did not answer: {exc}") \
                from exc
        except httpx.TransportError as exc:
            raise LabdConnectionError(f"no labd at {self._http.base_url}: {exc}") from exc
        if response.is_success:
            return response
        detail, message = _error_of(response)
        error = LabdAuthError if response.status_code == 401 else LabdAPIError
        raise error(response.status_code, message, detail)


_TEXT_COLUMNS = frozenset({"state", "controller", "estimate_kind", "disturbance", "fault"})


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
