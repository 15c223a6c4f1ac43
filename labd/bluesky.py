"""A running labd daemon as an ophyd-async device for Bluesky plans (the ``bluesky`` extra).

    from bluesky import RunEngine
    from bluesky.plans import list_scan
    from labd.bluesky import LabdBench

    RE = RunEngine()
    bench = LabdBench("http://127.0.0.1:8000", token="...", name="bench")
    bench.connect_in(RE)   # connect on the RunEngine's loop; e-stop on its abort and halt
    RE(list_scan([bench], bench, [0.2, 0.4, 0.6]))
    bench.close()

- ``bench.set(theta)``: the setpoint, as a movable; the move completes once
  ``|theta - theta_d| <= tolerance`` has held for ``settle_time`` (both configuration
  signals, in rad and s; ``move_timeout`` bounds the wait);
- readables: ``theta`` (hinted), ``theta_d``, ``pressures`` (the commanded chamber pressures,
  bar), ``estimate`` (the law's disturbance estimate; NaN when it has none) and ``state``, all
  from one ``GET /api/status`` per read, so an event's readings belong to the same moment;
- ``stage()`` arms the daemon and waits for RUNNING; ``unstage()`` disarms it (vented), as a
  plan's ``stage_decorator`` does around the scan;
- the RunEngine's ``abort()`` and ``halt()`` e-stop the daemon at once (the chambers vent,
  the state latches ESTOP), through :meth:`LabdBench.watch` (done by :meth:`connect_in`); so
  does ``stop(success=False)``.

It speaks HTTP (and the telemetry WebSocket) through :mod:`labd.client` only, like any script.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from bluesky.protocols import Movable, Stoppable
from bluesky.run_engine import RunEngine, call_in_bluesky_event_loop
from ophyd_async.core import (
    Array1D,
    AsyncStatus,
    StandardReadable,
    StandardReadableFormat,
    soft_signal_r_and_setter,
    soft_signal_rw,
)

from labd.client import AsyncLabdClient, LabdClient, LabdStateError

__all__ = ["LabdBench"]

_HALTING_STATES = ("aborting", "halting")


class LabdBench(StandardReadable, Movable[float], Stoppable):
    """One daemon at ``base_url``: its setpoint as a movable, its status as readables.

    ``token`` authorises the writes (default: ``$LABD_TOKEN``). ``tolerance_rad`` and
    ``settle_time_s`` say when a move has completed, ``move_timeout_s`` how long it may take
    (a move that does not settle in time fails its status); ``max_age_s`` lets reads within
    that time of each other share one status (the signals of one ``read()``).
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        token: str | None = None,
        *,
        tolerance_rad: float = 0.01,
        settle_time_s: float = 0.5,
        move_timeout_s: float = 30.0,
        arm_timeout_s: float = 10.0,
        max_age_s: float = 0.02,
        name: str = "",
    ) -> None:
        self._base_url = base_url
        self._token = token
        self._client = AsyncLabdClient(base_url, token, name="labd.bluesky")
        self._arm_timeout_s = arm_timeout_s
        self._max_age_s = max_age_s
        self._status: dict[str, Any] | None = None
        self._status_at = -math.inf
        self._status_lock = asyncio.Lock()
        self._setpoint = 0.0
        self._engine_estopped = False  # set by an abort or halt; cleared by stage()
        self._moves: set[asyncio.Task[Any]] = set()  # under way on the RunEngine's loop
        with self.add_children_as_readables(StandardReadableFormat.HINTED_UNCACHED_SIGNAL):
            self.theta, _ = soft_signal_r_and_setter(
                float, units="rad", getter=self._reader(_theta))
        with self.add_children_as_readables(StandardReadableFormat.UNCACHED_SIGNAL):
            self.theta_d, _ = soft_signal_r_and_setter(
                float, units="rad", getter=self._reader(_theta_d))
            self.pressures, _ = soft_signal_r_and_setter(
                Array1D[np.float64], units="bar", getter=self._reader(_pressures))
            self.estimate, _ = soft_signal_r_and_setter(
                float, getter=self._reader(_estimate))
            self.state, _ = soft_signal_r_and_setter(str, getter=self._reader(_state))
        with self.add_children_as_readables(StandardReadableFormat.CONFIG_SIGNAL):
            self.tolerance = soft_signal_rw(float, tolerance_rad, units="rad")
            self.settle_time = soft_signal_rw(float, settle_time_s, units="s")
            self.move_timeout = soft_signal_rw(float, move_timeout_s, units="s")
        super().__init__(name=name)

    # -- the status, shared by the signals of one read -------------------------------------

    def _reader(self, pick: Callable[[dict[str, Any]], Any]) -> Callable[[], Any]:
        async def read() -> Any:
            return pick(await self._fresh_status())
        return read

    async def _fresh_status(self) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        async with self._status_lock:  # concurrent readers share one request
            if self._status is None or loop.time() - self._status_at > self._max_age_s:
                self._status = await self._client.status()
                self._status_at = loop.time()
            return self._status

    # -- movable -----------------------------------------------------------------------------

    @AsyncStatus.wrap
    async def set(self, value: float) -> None:
        """Move the setpoint to ``value`` [rad]; done once theta has settled there."""
        move = asyncio.current_task()
        if move is not None:  # for close() to cancel
            self._moves.add(move)
            move.add_done_callback(self._moves.discard)
        tolerance = await self.tolerance.get_value()
        hold = await self.settle_time.get_value()
        timeout = await self.move_timeout.get_value()
        self._setpoint = float(value)
        await self._client.set_setpoint(self._setpoint)
        self._status = None  # the next read sees the new setpoint
        try:
            await self._client.wait_until_settled(tolerance_rad=tolerance, hold_s=hold,
                                                  timeout_s=timeout)
        except LabdStateError:
            if self._engine_estopped:  # the RunEngine's abort stopped this move on purpose
                return
            raise

    async def stop(self, success: bool = True) -> None:
        """Called by the RunEngine after moves; ``success=False`` (a failure) e-stops."""
        if not success:
            await self._client.estop()

    # -- stage: arm, unstage: disarm ---------------------------------------------------------

    @AsyncStatus.wrap
    async def stage(self) -> None:
        """Arm the daemon and wait until it is RUNNING."""
        await super().stage()
        self._engine_estopped = False
        await self._client.arm()
        await self._client.wait_for_state("RUNNING", timeout_s=self._arm_timeout_s)

    @AsyncStatus.wrap
    async def unstage(self) -> None:
        """Disarm (vent) unless the daemon is already IDLE or e-stopped."""
        try:
            if await self._client.state() not in ("IDLE", "ESTOP"):
                await self._client.disarm()
        finally:
            await super().unstage()

    # -- the RunEngine ------------------------------------------------------------------------

    def estop_now(self) -> str:
        """E-stop the daemon with a blocking request (from any thread); the new state."""
        with LabdClient(self._base_url, self._token, name="labd.bluesky") as lab:
            return lab.estop()

    def watch(self, RE: RunEngine) -> None:
        """E-stop the daemon the moment ``RE`` starts an abort or a halt.

        Chains any ``state_hook`` already installed. The e-stop is sent from whichever
        thread changes the RunEngine's state, before the plan's cleanup runs.
        """
        previous = RE.state_hook

        def hook(new: str, old: str) -> None:
            if new in _HALTING_STATES:
                self._engine_estopped = True
                self.estop_now()
            if previous is not None:
                previous(new, old)

        RE.state_hook = hook  # type: ignore[assignment]  # typed None in bluesky

    def connect_in(self, RE: RunEngine, timeout_s: float = 10.0) -> None:
        """Connect on ``RE``'s event loop, check the daemon answers, and :meth:`watch` ``RE``."""
        async def connect() -> None:
            await self.connect(timeout=timeout_s)
            await self._client.status()

        call_in_bluesky_event_loop(connect(), timeout=timeout_s + 5.0)
        self.watch(RE)

    def close(self) -> None:
        """Cancel a move still under way, then close the connections to the daemon.

        A halted plan leaves its move running on the RunEngine's loop, where the
        connections live; it cannot finish once they are closed. Requests in flight (a
        disarm among them) get their answers first.
        """
        async def close() -> None:
            moves = [task for task in self._moves if not task.done()]
            for task in moves:
                task.cancel()
            await asyncio.gather(*moves, return_exceptions=True)
            await self._client.close()

        call_in_bluesky_event_loop(close())


def _theta(status: dict[str, Any]) -> float:
    return _number(status["measurement"]["theta_rad"])


def _theta_d(status: dict[str, Any]) -> float:
    return _number(status["setpoint"]["theta_rad"])


def _pressures(status: dict[str, Any]) -> np.ndarray[Any, np.dtype[np.float64]]:
    return np.array([_number(p) for p in status["command"]["pressures_bar"]], dtype=np.float64)


def _estimate(status: dict[str, Any]) -> float:
    return _number(status.get("estimate"))


def _state(status: dict[str, Any]) -> str:
    return str(status["state"])


def _number(value: Any) -> float:
    return float(value) if isinstance(value, int | float) else math.nan

