"""The asynchronous NDI Aurora driver (ndi-aurora.md sections 1-8 and 15).

``AuroraDriver(await open_transport(url))``; ``await driver.start()`` probes and sets up the
tracker (INIT, a serial break and RESET if INIT gets no answer, VER 4, COMM to the target baud,
the PHSR 01/02/03 handle flow with PHF/PINIT/PENA, TSTART) and then keeps polling ``BX 0801``
(``TX 0801`` if BX is refused, or if asked for) from a task. Consumers never wait on the port:
:meth:`AuroraDriver.latest` returns the newest sample at once; :meth:`AuroraDriver.next_sample`
waits for the next one.

Frame numbers decide what is new: a reply whose frame number did not advance is a repeat
(counted, not published); a jump counts the frames skipped; a step backwards means the device
restarted its counter. Corrupted replies (CRC), unparseable ones and timeouts are counted and
the next poll resynchronises; a run of them, or the port vanishing, makes the driver reopen the
port and run start-up again, until it succeeds or :meth:`AuroraDriver.stop` is called.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, replace
from enum import Enum
from typing import Literal, TypeVar

from labd.hardware._transport import SerialTransport, TransportError, TransportTimeout
from labd.hardware.aurora._codec import (
    BX_HEADER_SIZE,
    BX_START,
    HandleTransform,
    PortHandle,
    SystemStatus,
    TrackingReply,
    decode_bx_header,
    decode_bx_reply,
    decode_phsr,
    decode_reply,
    decode_tx_reply,
    encode_command,
)
from labd.hardware.aurora._errors import (
    AuroraCRCError,
    AuroraDisconnected,
    AuroraError,
    AuroraProtocolError,
    AuroraReplyError,
    AuroraSetupError,
    AuroraTimeout,
)

#: COMM baud codes (Guide p.16-17).
COMM_BAUD_CODES: dict[int, str] = {
    9600: "0",
    14400: "1",
    19200: "2",
    38400: "3",
    57600: "4",
    115200: "5",
    921600: "6",
    230400: "A",
}
_FRAME_STEP = 8
_T = TypeVar("_T")
_FRAME_MODULUS = 1 << 32


class DriverState(Enum):
    """Where the driver is in its lifecycle."""

    IDLE = "idle"
    STARTING = "starting"
    STREAMING = "streaming"
    RECONNECTING = "reconnecting"
    FAILED = "failed"
    CLOSED = "closed"


@dataclass(frozen=True)
class AuroraSettings:
    """How the driver talks to the tracker.

    Attributes:
        baudrate: the speed COMM switches to after INIT [baud]; 9600 sends no COMM.
        reply_format: ``"bx"`` (binary) or ``"tx"`` (text) tracking replies.
        poll_period_s: time between BX/TX requests [s]; half the 25 ms frame period, so a
            new frame is seen within 12.5 ms of being measured.
        reply_timeout_s: longest wait for an ordinary reply [s].
        setup_timeout_s: longest wait for PINIT and TSTART, which may take seconds [s].
        reset_timeout_s: longest wait for ``RESET`` after a serial break [s].
        max_consecutive_failures: failed polls in a row that trigger a reconnection.
        reconnect: reopen the port and restart after a failure (else the driver fails).
        reconnect_delay_s: first and longest pause between reconnection attempts [s].
    """

    baudrate: int = 115200
    reply_format: Literal["bx", "tx"] = "bx"
    poll_period_s: float = 0.0125
    reply_timeout_s: float = 0.5
    setup_timeout_s: float = 6.0
    reset_timeout_s: float = 3.0
    max_consecutive_failures: int = 8
    reconnect: bool = True
    reconnect_delay_s: tuple[float, float] = (0.05, 1.0)

    def __post_init__(self) -> None:
        if self.baudrate not in COMM_BAUD_CODES:
            raise ValueError(f"baudrate {self.baudrate} has no COMM code")
        if self.reply_format not in ("bx", "tx"):
            raise ValueError(f"reply_format must be 'bx' or 'tx', got {self.reply_format!r}")


@dataclass(frozen=True)
class TrackerSample:
    """A tracking frame the driver had not seen before.

    Attributes:
        frame: the newest frame number among the handles (+8 per 25 ms), or None when every
            handle is disabled (such replies carry no frame number).
        received_s: the driver's clock when the reply was complete [s].
        handles: every handle block of the reply (status, ``quat_wxyz``, ``pos_mm`` ...).
        system_status: the reply's system status bits.
        frames_skipped: frames measured since the previous sample but never polled (0 when
            consecutive; 0 as well after the device restarted its counter).
    """

    frame: int | None
    received_s: float
    handles: tuple[HandleTransform, ...]
    system_status: SystemStatus
    frames_skipped: int = 0

    def handle(self, number: int) -> HandleTransform | None:
        """Return the block of port handle ``number``, if the reply has one."""
        return next((h for h in self.handles if h.handle == number), None)


@dataclass(frozen=True)
class AuroraStats:
    """Counters since the driver was created."""

    polls: int = 0
    new_frames: int = 0
    repeated_frames: int = 0
    skipped_frames: int = 0
    backwards_frames: int = 0
    crc_errors: int = 0
    protocol_errors: int = 0
    device_errors: int = 0
    timeouts: int = 0
    consecutive_failures: int = 0
    reconnects: int = 0
    start_ups: int = 0


class AuroraDriver:
    """An NDI Aurora on a :class:`SerialTransport`, polled from a background task.

    The driver owns the transport from here on: :meth:`stop` closes it and reconnection
    reopens it. ``clock`` gives ``received_s`` (default: ``time.monotonic``).
    """

    def __init__(
        self,
        transport: SerialTransport,
        settings: AuroraSettings | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._transport = transport
        self.settings = settings or AuroraSettings()
        self._clock = clock
        self._format = self.settings.reply_format
        self._state = DriverState.IDLE
        self._stats = AuroraStats()
        self._io_lock = asyncio.Lock()
        self._task: asyncio.Task[None] | None = None
        self._latest: TrackerSample | None = None
        self._sample_event = asyncio.Event()
        self._last_frame: int | None = None
        self.firmware: str | None = None
        self.handles: tuple[int, ...] = ()
        self.last_error: AuroraError | None = None

    # -- public API ----------------------------------------------------------------------------

    @property
    def state(self) -> DriverState:
        """Lifecycle state."""
        return self._state

    @property
    def stats(self) -> AuroraStats:
        """A snapshot of the counters."""
        return self._stats

    @property
    def reply_format(self) -> Literal["bx", "tx"]:
        """The tracking reply in use (``"tx"`` after a fallback from a refused BX)."""
        return self._format

    async def start(self) -> None:
        """Set the tracker up and start polling; raises :class:`AuroraError` if set-up fails."""
        if self._state is not DriverState.IDLE:
            raise RuntimeError(f"start() in state {self._state.value}")
        self._set_state(DriverState.STARTING)
        try:
            if not self._transport.is_open:
                await self._reopen()
            await self._start_up()
        except BaseException:
            self._set_state(DriverState.FAILED)
            raise
        self._set_state(DriverState.STREAMING)
        self._task = asyncio.create_task(self._poll_guarded(), name="labd-aurora-poll")

    async def stop(self) -> None:
        """Stop polling, send TSTOP if the port still answers, close the port; idempotent."""
        if self._state is DriverState.CLOSED:
            return
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._transport.is_open and self._state is DriverState.STREAMING:
            with contextlib.suppress(AuroraError):
                await self._command("TSTOP", timeout_s=self.settings.reply_timeout_s)
        await self._transport.close()
        self._set_state(DriverState.CLOSED)

    def latest(self) -> TrackerSample | None:
        """Return the newest sample, without waiting; None before the first one."""
        return self._latest

    def is_fresh(self, max_age_s: float) -> bool:
        """Tell whether a new frame arrived within the last ``max_age_s`` [s]."""
        latest = self._latest
        return latest is not None and self._clock() - latest.received_s <= max_age_s

    async def next_sample(self, timeout_s: float | None = None) -> TrackerSample:
        """Wait for the next new sample.

        Raises :class:`AuroraTimeout` after ``timeout_s`` [s] (None: wait for ever), and
        :class:`AuroraDisconnected`, naming the last error, if the driver stops or fails.
        """
        event = self._sample_event
        previous = self._latest
        try:
            async with asyncio.timeout(timeout_s):
                while self._latest is previous:
                    self._raise_if_finished()
                    await event.wait()
                    event = self._sample_event
        except TimeoutError:
            raise AuroraTimeout(f"no new tracker frame in {timeout_s:g} s") from None
        assert self._latest is not None
        return self._latest

    async def wait_for_state(self, *states: DriverState, timeout_s: float) -> DriverState:
        """Wait until the driver is in one of ``states``; AuroraTimeout after ``timeout_s``."""
        try:
            async with asyncio.timeout(timeout_s):
                while self._state not in states:
                    await self._sample_event.wait()
        except TimeoutError:
            names = ", ".join(state.value for state in states)
            raise AuroraTimeout(
                f"driver still {self._state.value} after {timeout_s:g} s, not {names}"
            ) from None
        return self._state

    async def samples(self) -> AsyncIterator[TrackerSample]:
        """Every new sample, as it arrives, until the driver stops."""
        while True:
            try:
                yield await self.next_sample()
            except AuroraError:
                if self._state in (DriverState.CLOSED, DriverState.FAILED):
                    return
                raise

    async def __aenter__(self) -> AuroraDriver:
        try:
            await self.start()
        except BaseException:
            await self.stop()
            raise
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.stop()

    # -- start-up ------------------------------------------------------------------------------

    async def _start_up(self) -> None:
        self._stats = replace(self._stats, start_ups=self._stats.start_ups + 1)
        await self._transport_call(self._transport.set_baudrate(9600))
        await self._probe()
        self.firmware = await self._firmware()
        if self.settings.baudrate != 9600:
            code = COMM_BAUD_CODES[self.settings.baudrate]
            await self._command("COMM", f"{code}0000")  # 8N1, no handshake
            await asyncio.sleep(0.1)  # the Guide: switch ~100 ms after OKAY
            await self._transport_call(self._transport.set_baudrate(self.settings.baudrate))
        self.handles = await self._enable_handles()
        await self._command("TSTART", timeout_s=self.settings.setup_timeout_s)
        self._last_frame = None

    async def _probe(self) -> None:
        try:
            await self._command("INIT")
            return
        except (AuroraTimeout, AuroraCRCError, AuroraProtocolError, AuroraReplyError):
            pass
        # No sense at 9600: the device may still be at a faster speed; a break resets it.
        await self._transport_call(self._transport.send_break(0.25))
        raw = await self._read_line(self.settings.reset_timeout_s)
        if decode_reply(raw, "serial break") != "RESET":
            raise AuroraProtocolError(f"expected RESET after a serial break, got {raw!r}")
        await self._command("INIT")

    async def _firmware(self) -> str | None:
        try:
            text = await self._command("VER", "4")
        except (AuroraReplyError, AuroraProtocolError):
            return None
        for line in text.split("\n"):
            if line.startswith("Freeze Tag:"):
                return line.partition(":")[2].strip()
        return None

    async def _enable_handles(self) -> tuple[int, ...]:
        for entry in await self._phsr("01"):
            await self._command("PHF", f"{entry.handle:02X}")
        # Each pass may reveal another handle (the second channel of a dual 5-DOF tool).
        for _ in range(16):
            pending = await self._phsr("02")
            if not pending:
                break
            for entry in pending:
                await self._command(
                    "PINIT", f"{entry.handle:02X}", timeout_s=self.settings.setup_timeout_s
                )
        for _ in range(16):
            pending = await self._phsr("03")
            if not pending:
                break
            for entry in pending:
                await self._command("PENA", f"{entry.handle:02X}D")
        enabled = tuple(entry.handle for entry in await self._phsr("04"))
        if not enabled:
            raise AuroraSetupError("no sensor could be enabled: is a tool plugged in?")
        return enabled

    async def _phsr(self, option: str) -> tuple[PortHandle, ...]:
        return decode_phsr(await self._command("PHSR", option))

    async def _restart_tracking(self) -> None:
        """Take in a tool plugged in while tracking: TSTOP, the handle flow, TSTART."""
        await self._command("TSTOP")
        self.handles = await self._enable_handles()
        await self._command("TSTART", timeout_s=self.settings.setup_timeout_s)

    # -- polling -------------------------------------------------------------------------------

    async def _poll_guarded(self) -> None:
        try:
            await self._poll_forever()
        except Exception as exc:  # a bug, not the device: fail visibly instead of going quiet
            error = AuroraError(f"the polling task crashed: {exc!r}")
            error.__cause__ = exc
            self.last_error = error
            self._set_state(DriverState.FAILED)

    async def _poll_forever(self) -> None:
        period = self.settings.poll_period_s
        next_poll = self._clock()
        while True:
            try:
                reply = await self._poll_once()
            except AuroraDisconnected as exc:
                self.last_error = exc
                if not await self._recover():
                    return
                next_poll = self._clock()
                continue
            except AuroraError as exc:
                self._count_failure(exc)
                if self._stats.consecutive_failures >= self.settings.max_consecutive_failures:
                    if not await self._recover():
                        return
                    next_poll = self._clock()
                    continue
            else:
                self._stats = replace(self._stats, consecutive_failures=0)
                self._publish(reply)
                if reply.system_status & SystemStatus.PORT_OCCUPIED:
                    with contextlib.suppress(AuroraError):
                        await self._restart_tracking()
            # Absolute deadlines; a late poll skips the missed slots instead of bursting.
            next_poll += period
            now = self._clock()
            if next_poll < now:
                next_poll = now + period - (now - next_poll) % period
            await asyncio.sleep(next_poll - now)

    async def _poll_once(self) -> TrackingReply:
        self._stats = replace(self._stats, polls=self._stats.polls + 1)
        if self._format == "tx":
            return decode_tx_reply(await self._command("TX", "0801"))
        try:
            return await self._bx()
        except AuroraReplyError as exc:
            if exc.code != 0x01:
                raise
            self._format = "tx"  # this firmware has no BX: fall back to TX for good
            return decode_tx_reply(await self._command("TX", "0801"))

    async def _bx(self) -> TrackingReply:
        timeout_s = self.settings.reply_timeout_s
        async with self._io_lock:
            await self._send(encode_command("BX", "0801"))
            start = await self._read(self._transport.read_exactly(2, timeout_s=timeout_s))
            if start == b"ER":  # BX answers in ASCII only to refuse: ERRORxx<CRC16><CR>
                raw = start + await self._read_line(timeout_s)
                decode_reply(raw, "BX:0801")
                raise AuroraProtocolError(f"BX reply {raw!r} is neither binary nor an error")
            if start != BX_START:
                # Garbage (e.g. a corrupted start sequence): the next poll discards the rest.
                raise AuroraProtocolError(f"BX reply starts with {start.hex(' ')}, not c4 a5")
            header = start + await self._read(
                self._transport.read_exactly(BX_HEADER_SIZE - 2, timeout_s=timeout_s)
            )
            length = decode_bx_header(header)
            rest = await self._read(self._transport.read_exactly(length + 2, timeout_s=timeout_s))
        return decode_bx_reply(header + rest)

    def _publish(self, reply: TrackingReply) -> None:
        frames = [h.frame for h in reply.handles if h.frame is not None]
        frame = max(frames) if frames else None
        skipped = 0
        if frame is not None and self._last_frame is not None:
            step = (frame - self._last_frame) % _FRAME_MODULUS
            if step == 0:
                self._stats = replace(self._stats, repeated_frames=self._stats.repeated_frames + 1)
                return
            if step < _FRAME_MODULUS // 2:
                skipped = max(0, step // _FRAME_STEP - 1)
            else:
                self._stats = replace(
                    self._stats, backwards_frames=self._stats.backwards_frames + 1
                )
        elif (
            frame is None
            and self._latest is not None
            and self._latest.frame is None
            and self._latest.handles == reply.handles
        ):
            return  # every handle disabled: no frame number; publish changes, not every poll
        if frame is not None:
            self._last_frame = frame
        self._stats = replace(
            self._stats,
            new_frames=self._stats.new_frames + 1,
            skipped_frames=self._stats.skipped_frames + skipped,
        )
        self._latest = TrackerSample(
            frame=frame,
            received_s=self._clock(),
            handles=reply.handles,
            system_status=reply.system_status,
            frames_skipped=skipped,
        )
        self._wake_waiters()

    def _count_failure(self, exc: AuroraError) -> None:
        self.last_error = exc
        stats = self._stats
        if isinstance(exc, AuroraCRCError):
            stats = replace(stats, crc_errors=stats.crc_errors + 1)
        elif isinstance(exc, AuroraTimeout):
            stats = replace(stats, timeouts=stats.timeouts + 1)
        elif isinstance(exc, AuroraReplyError):
            stats = replace(stats, device_errors=stats.device_errors + 1)
        else:
            stats = replace(stats, protocol_errors=stats.protocol_errors + 1)
        self._stats = replace(stats, consecutive_failures=stats.consecutive_failures + 1)

    async def _recover(self) -> bool:
        """Reopen the port and start again; False if reconnection is switched off."""
        if not self.settings.reconnect:
            self._set_state(DriverState.FAILED)
            return False
        self._set_state(DriverState.RECONNECTING)
        first, longest = self.settings.reconnect_delay_s
        delay = first
        while True:
            try:
                await self._reopen()
                await self._start_up()
                break
            except AuroraError as exc:
                self.last_error = exc
            await asyncio.sleep(delay)
            delay = min(2 * delay, longest)
        self._stats = replace(
            self._stats, reconnects=self._stats.reconnects + 1, consecutive_failures=0
        )
        self._set_state(DriverState.STREAMING)
        return True

    # -- commands and the port -------------------------------------------------------------------

    async def _command(self, name: str, params: str = "", *, timeout_s: float | None = None) -> str:
        """Send ``NAME:params`` with its CRC; return the checked reply text."""
        async with self._io_lock:
            await self._send(encode_command(name, params))
            raw = await self._read_line(timeout_s or self.settings.reply_timeout_s)
        return decode_reply(raw, f"{name}:{params}")

    async def _send(self, data: bytes) -> None:
        # The Guide's flow rule: one command in flight; drop leftovers of a garbled reply.
        self._transport.discard_input()
        await self._transport_call(self._transport.write(data))

    async def _read_line(self, timeout_s: float) -> bytes:
        return await self._read(self._transport.read_until(b"\r", timeout_s=timeout_s))

    async def _read(self, pending: Awaitable[bytes]) -> bytes:
        return await self._transport_call(pending)

    async def _transport_call(self, pending: Awaitable[_T]) -> _T:
        """Await a transport coroutine, translating its errors into the driver's."""
        try:
            return await pending
        except TransportTimeout as exc:
            raise AuroraTimeout(str(exc)) from exc
        except TransportError as exc:
            raise AuroraDisconnected(str(exc)) from exc

    async def _reopen(self) -> None:
        await self._transport_call(self._transport.open())

    def _set_state(self, state: DriverState) -> None:
        self._state = state
        self._wake_waiters()

    def _wake_waiters(self) -> None:
        event, self._sample_event = self._sample_event, asyncio.Event()
        event.set()

    def _raise_if_finished(self) -> None:
        if self._state in (DriverState.CLOSED, DriverState.FAILED):
            reason = f": {self.last_error}" if self.last_error is not None else ""
            raise AuroraDisconnected(f"the driver is {self._state.value}{reason}")
