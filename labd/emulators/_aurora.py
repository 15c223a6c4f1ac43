"""An NDI Aurora that speaks the Combined API from the device's side (ndi-aurora.md section 14).

:class:`AuroraDevice` is the device without I/O: bytes in, reply bytes out, time from an injected
clock. :class:`AuroraEmulator` serves it on a pseudo-terminal from one thread, so any program
(labd's driver, ndicapi, a terminal) can open the slave path as if it were the tracker's USB port.

What it models: the probe (INIT answers at once at any "baud"; a pty carries no break), COMM as
state only (a pty ignores baud rates), the port-handle flow PHSR/PINIT/PENA/PDIS/PHF, TSTART
(option 80 resets the frame counter) and TSTOP, BX and TX with options 0001 and 0800, CRC
checks on format-1 commands (``ERROR04``), mode checks (``ERROR0C``), one 5-DOF sensor on
handle 0x0A that can go missing (the pose source returns None), leave the characterised volume
or be unplugged (DISABLED), noise of 0.7 mm and 0.2 degrees RMS from a seeded generator, and a
frame counter that advances by 8 every 25 ms (40 Hz). BX/TX return the latest frame: the pose
is sampled at most once per frame, so polling faster repeats frame numbers as the device does.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import ClassVar

import numpy as np

from labd.hardware.aurora import (
    AuroraProtocolError,
    Command,
    HandleFlags,
    HandleStatus,
    HandleTransform,
    PortHandle,
    PortStatus,
    SystemStatus,
    TrackingReply,
    decode_command,
    encode_bx_reply,
    encode_error_reply,
    encode_phsr,
    encode_reply,
    encode_tx_reply,
)
from labd.model import BaseFrame, base_to_field_mm, coil_axis, quat_from_bending, quat_multiply

FRAME_PERIOD_S = 0.025
FRAME_STEP = 8  # the Guide: "incremented by 8 at a constant rate of 40 Hz"
_MAX_COMMAND_BYTES = 1024
_BAUD_CODES = frozenset("0123456A7")


@dataclass(frozen=True)
class SensorPose:
    """Pose of the 5-DOF sensor in the field generator frame F.

    ``pos_mm``: position [mm]; ``quat_wxyz``: orientation, scalar first, its z-axis the coil.
    """

    pos_mm: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]


PoseSource = Callable[[], SensorPose | None]


def sensor_pose_from_bending(
    theta: float,
    phi: float,
    tip_pos_mm: Sequence[float],
    base: BaseFrame | None = None,
    *,
    roll_rad: float = 0.0,
) -> SensorPose:
    """Build the sensor pose in F for a tip bent by ``theta`` in the plane ``phi`` [rad].

    ``tip_pos_mm`` is the tip position in the base frame B [mm]; ``base`` places B in F
    (default: B = F). ``roll_rad`` turns the sensor about its own axis, which a 5-DOF sensor
    cannot see. Inverse of :func:`labd.model.bending_angles` on the returned quaternion.
    """
    frame = base or BaseFrame()
    quat = quat_from_bending(theta, phi, frame, roll_rad=roll_rad)
    pos = base_to_field_mm(tip_pos_mm, frame)
    return SensorPose(
        pos_mm=(float(pos[0]), float(pos[1]), float(pos[2])),
        quat_wxyz=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
    )


@dataclass(frozen=True)
class AuroraEmulatorConfig:
    """What the emulated tracker reports about itself and how good its measurements are.

    ``pos_noise_mm`` is the RMS length of the 3-D position error, ``angle_noise_deg`` the
    RMS angle between the reported and the true coil axis. ``volume_*_mm`` bound the
    characterised volume in F (a planar field generator's cube, roughly). A ``freeze_tag``
    of ``AURORA Rev 007`` or ``008`` makes scikit-surgerynditracker poll TX instead of BX.
    """

    handle: int = 0x0A
    freeze_tag: str = "AURORA Rev 011"
    serial_number: str = "D4-00000"
    api_revision: str = "D.001.007"
    pos_noise_mm: float = 0.7
    angle_noise_deg: float = 0.2
    volume_min_mm: tuple[float, float, float] = (-250.0, -250.0, -550.0)
    volume_max_mm: tuple[float, float, float] = (250.0, 250.0, -50.0)
    supports_bx: bool = True
    seed: int = 0


class _Mode(Enum):
    SETUP = "setup"
    TRACKING = "tracking"


@dataclass
class _Handle:
    number: int
    allocated: bool = False
    flags: HandleFlags = field(default_factory=lambda: HandleFlags(0))
    ever_enabled: bool = False


@dataclass
class DeviceCounters:
    """What the emulated device has seen, for tests and diagnostics."""

    commands: Counter[str] = field(default_factory=Counter)
    crc_errors: int = 0
    bad_commands: int = 0
    corrupted_replies: int = 0


class AuroraDevice:
    """The Aurora's command interpreter, without I/O.

    Feed received bytes to :meth:`receive`; it returns the bytes to send back. Not thread-safe:
    one thread drives it (the emulator's server thread). Attributes a test or bench may change
    at any time: ``sensor_plugged`` (False: the tool is unplugged and reports DISABLED) and
    ``responsive`` (False: a hung device that reads commands and never answers).
    """

    def __init__(
        self,
        pose_source: PoseSource,
        config: AuroraEmulatorConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config or AuroraEmulatorConfig()
        self._pose_source = pose_source
        self._clock = clock
        self._rng = np.random.default_rng(self.config.seed)
        self.counters = DeviceCounters()
        self.sensor_plugged = True
        self.responsive = True
        self.last_pose_error: Exception | None = None
        self._corrupt_pending = 0
        self._pending = bytearray()
        self.power_cycle()

    def power_cycle(self) -> None:
        """Back to the power-up state: Setup mode, 9600 baud, frame counter from 0."""
        self._mode = _Mode.SETUP
        self._initialised = False
        self.baud_code = "0"
        self._handle = _Handle(self.config.handle)
        self._epoch_s = self._clock()
        self._frame_offset = 0
        self._sampled_tick: int | None = None
        self._sampled_pose: SensorPose | None = None
        self._system_events = SystemStatus(0)
        self._pending.clear()

    @property
    def tracking(self) -> bool:
        """True between TSTART and TSTOP (or INIT)."""
        return self._mode is _Mode.TRACKING

    def corrupt_replies(self, count: int = 1) -> None:
        """Flip one bit in each of the next ``count`` replies, as line noise would."""
        self._corrupt_pending += count

    def frame_number(self) -> int:
        """Return the current frame number: +8 per 25 ms since power-up or ``TSTART 80``."""
        return (self._frame_offset + FRAME_STEP * self._tick()) & 0xFFFFFFFF

    def _tick(self) -> int:
        # The 1e-9 keeps a clock stepped by exactly 25 ms from landing just short of a frame.
        return math.floor((self._clock() - self._epoch_s) / FRAME_PERIOD_S + 1e-9)

    def receive(self, data: bytes) -> bytes:
        """Take bytes from the host; return the replies to every complete command in them."""
        if not self.responsive:
            return b""
        self._pending += data
        out = bytearray()
        while (end := self._pending.find(b"\r")) >= 0:
            line = bytes(self._pending[: end + 1])
            del self._pending[: end + 1]
            out += self._maybe_corrupt(self._respond(line))
        if len(self._pending) > _MAX_COMMAND_BYTES:
            self._pending.clear()
            out += encode_error_reply(0x02)
        return bytes(out)

    # -- command interpreter -------------------------------------------------------------------

    def _respond(self, line: bytes) -> bytes:
        try:
            command = decode_command(line)
        except AuroraProtocolError:
            self.counters.bad_commands += 1
            return encode_error_reply(0x01)
        self.counters.commands[command.name] += 1
        if not command.crc_ok:
            self.counters.crc_errors += 1
            return encode_error_reply(0x04)
        handler = self._HANDLERS.get(command.name)
        if handler is None:
            return encode_error_reply(0x01)
        return handler(self, command)

    def _setup_only(self) -> bytes | None:
        return encode_error_reply(0x0C) if self._mode is _Mode.TRACKING else None

    def _init(self, command: Command) -> bytes:
        self._mode = _Mode.SETUP
        self._initialised = True
        return encode_reply("OKAY")

    def _reset(self, command: Command) -> bytes:
        soft = command.params.strip() == "0"
        self.power_cycle()
        return encode_reply("OKAY" if soft else "RESET")

    def _comm(self, command: Command) -> bytes:
        params = command.params.upper()
        if len(params) != 5:
            return encode_error_reply(0x07)
        if params[0] not in _BAUD_CODES or any(c not in "012" for c in params[1:]):
            return encode_error_reply(0x23)
        self.baud_code = params[0]
        return encode_reply("OKAY")

    def _apirev(self, command: Command) -> bytes:
        return encode_reply(self.config.api_revision)

    def _ver(self, command: Command) -> bytes:
        if refused := self._setup_only():
            return refused
        option = command.params.strip()
        if option in ("0", "4"):
            tag = self.config.freeze_tag + (".000" if option == "4" else "")
            text = (
                "Aurora Control Firmware\n"
                f"NDI S/N: {self.config.serial_number}\n"
                "Characterization Date: 2016-12-21\n"
                f"Freeze Tag: {tag}\n"
                "Freeze Date: 2013-07-25\n"
                "(C) Northern Digital Inc.\n"
            )
            return encode_reply(text)
        if option in ("5", "7", "8"):
            return encode_reply(self.config.freeze_tag[-3:])
        return encode_error_reply(0x23)

    def _beep(self, command: Command) -> bytes:
        ok = command.params.strip() in tuple("123456789")
        return encode_reply("1") if ok else encode_error_reply(0x23)

    def _echo(self, command: Command) -> bytes:
        return encode_reply(command.params)

    def _get(self, command: Command) -> bytes:
        if command.params.strip().lower() == "info.timeout.pinit":
            return encode_reply("Info.Timeout.PINIT=5\n")
        return encode_error_reply(0x23)

    def _phsr(self, command: Command) -> bytes:
        if refused := self._setup_only():
            return refused
        if not self._initialised:
            return encode_error_reply(0x10)
        option = command.params.strip() or "00"
        handle = self._handle
        if self.sensor_plugged and not handle.allocated:
            handle.allocated, handle.flags = True, HandleFlags.OCCUPIED
        flags = handle.flags
        occupied = bool(flags & HandleFlags.OCCUPIED)
        initialised = bool(flags & HandleFlags.INITIALISED)
        enabled = bool(flags & HandleFlags.ENABLED)
        selectors = {
            "00": handle.allocated,
            "01": handle.allocated and not occupied,
            "02": occupied and not initialised,
            "03": initialised and not enabled,
            "04": enabled,
        }
        if option not in selectors:
            return encode_error_reply(0x23)
        listed = [PortHandle(handle.number, flags)] if selectors[option] else []
        return encode_reply(encode_phsr(listed))

    def _parse_handle(self, params: str) -> _Handle | bytes:
        try:
            number = int(params[:2], 16)
        except ValueError:
            return encode_error_reply(0x08)
        if number != self._handle.number or not self._handle.allocated:
            return encode_error_reply(0x08 if number < 0x0A else 0x2B)
        return self._handle

    def _pinit(self, command: Command) -> bytes:
        if refused := self._setup_only():
            return refused
        handle = self._parse_handle(command.params)
        if isinstance(handle, bytes):
            return handle
        if not handle.flags & HandleFlags.OCCUPIED:
            return encode_error_reply(0x0D)
        handle.flags |= HandleFlags.INITIALISED
        return encode_reply("OKAY")

    def _pena(self, command: Command) -> bytes:
        if refused := self._setup_only():
            return refused
        handle = self._parse_handle(command.params)
        if isinstance(handle, bytes):
            return handle
        if len(command.params) != 3 or command.params[2].upper() not in "SDB":
            return encode_error_reply(0x23)
        if not handle.flags & HandleFlags.INITIALISED:
            return encode_error_reply(0x0E)
        handle.flags |= HandleFlags.ENABLED
        handle.ever_enabled = True
        return encode_reply("OKAY")

    def _pdis(self, command: Command) -> bytes:
        if refused := self._setup_only():
            return refused
        handle = self._parse_handle(command.params)
        if isinstance(handle, bytes):
            return handle
        handle.flags &= ~HandleFlags.ENABLED
        return encode_reply("OKAY")

    def _phf(self, command: Command) -> bytes:
        if refused := self._setup_only():
            return refused
        handle = self._parse_handle(command.params)
        if isinstance(handle, bytes):
            return handle
        self._handle = _Handle(handle.number)
        return encode_reply("OKAY")

    def _tstart(self, command: Command) -> bytes:
        if refused := self._setup_only():
            return refused
        if not self._initialised:
            return encode_error_reply(0x10)
        try:
            option = int(command.params.strip() or "0", 16)
        except ValueError:
            return encode_error_reply(0x23)
        if option & 0x80:
            self._epoch_s, self._frame_offset = self._clock(), 0
            self._sampled_tick = None
        self._mode = _Mode.TRACKING
        return encode_reply("OKAY")

    def _tstop(self, command: Command) -> bytes:
        if self._mode is not _Mode.TRACKING:
            return encode_error_reply(0x0C)
        self._mode = _Mode.SETUP
        return encode_reply("OKAY")

    def _bx(self, command: Command) -> bytes:
        if not self.config.supports_bx:
            return encode_error_reply(0x01)
        return self._tracking_reply(command, encode_bx_reply)

    def _tx(self, command: Command) -> bytes:
        return self._tracking_reply(command, encode_tx_reply)

    def _tracking_reply(self, command: Command, encode: Callable[[TrackingReply], bytes]) -> bytes:
        if self._mode is not _Mode.TRACKING:
            return encode_error_reply(0x0C)
        try:
            option = int(command.params.strip() or "0001", 16)
        except ValueError:
            return encode_error_reply(0x23)
        if not option & 0x0001 or option & ~0x0801:
            return encode_error_reply(0x23)  # other reply options are not emulated
        return encode(self._tracking_frame(report_out_of_volume=bool(option & 0x0800)))

    # -- the sensor ----------------------------------------------------------------------------

    def _tracking_frame(self, *, report_out_of_volume: bool) -> TrackingReply:
        frame = self.frame_number()
        handle = self._handle
        self._track_plugging()
        system_status = self._system_events
        self._system_events = SystemStatus(0)  # events are reported once
        blocks: list[HandleTransform] = []
        if handle.allocated:
            enabled = bool(handle.flags & HandleFlags.ENABLED) and self.sensor_plugged
            if not enabled:
                blocks.append(HandleTransform(handle.number, HandleStatus.DISABLED))
            else:
                blocks.append(self._sensor_block(frame, report_out_of_volume))
        return TrackingReply(tuple(blocks), system_status)

    def _track_plugging(self) -> None:
        handle = self._handle
        occupied = bool(handle.flags & HandleFlags.OCCUPIED)
        if handle.allocated and occupied and not self.sensor_plugged:
            handle.flags = HandleFlags(0)  # unplugged: to be freed (PHSR 01)
            self._system_events |= SystemStatus.PORT_UNOCCUPIED
        elif self.sensor_plugged and not occupied:
            handle.allocated, handle.flags = True, HandleFlags.OCCUPIED
            self._system_events |= SystemStatus.PORT_OCCUPIED

    def _sensor_block(self, frame: int, report_out_of_volume: bool) -> HandleTransform:
        pose = self._noisy_pose()
        port_status = PortStatus.OCCUPIED | PortStatus.INITIALISED | PortStatus.ENABLED
        if pose is None:
            return HandleTransform(
                self._handle.number, HandleStatus.MISSING, port_status=port_status, frame=frame
            )
        low, high = np.asarray(self.config.volume_min_mm), np.asarray(self.config.volume_max_mm)
        pos = np.asarray(pose.pos_mm)
        if np.any(pos < low) or np.any(pos > high):
            port_status |= PortStatus.OUT_OF_VOLUME
            if not report_out_of_volume:
                return HandleTransform(
                    self._handle.number, HandleStatus.MISSING, port_status=port_status, frame=frame
                )
        return HandleTransform(
            self._handle.number,
            HandleStatus.VALID,
            quat_wxyz=pose.quat_wxyz,
            pos_mm=pose.pos_mm,
            indicator=0.0,  # always 0 for 5-DOF sensors
            port_status=port_status,
            frame=frame,
        )

    def _noisy_pose(self) -> SensorPose | None:
        tick = self._tick()
        if tick != self._sampled_tick:
            self._sampled_tick = tick
            self._sampled_pose = self._add_noise(self._true_pose())
        return self._sampled_pose

    def _true_pose(self) -> SensorPose | None:
        try:
            return self._pose_source()
        except Exception as exc:  # a broken bench must not kill the device: report missing
            self.last_pose_error = exc
            return None

    def _add_noise(self, pose: SensorPose | None) -> SensorPose | None:
        if pose is None:
            return None
        # Per-axis sigmas chosen so the RMS of the 3-D error (2-D for the axis tilt) is the spec.
        pos_sigma = self.config.pos_noise_mm / math.sqrt(3.0)
        tilt_sigma = math.radians(self.config.angle_noise_deg) / math.sqrt(2.0)
        pos = np.asarray(pose.pos_mm, dtype=np.float64) + self._rng.normal(0.0, pos_sigma, 3)
        axis = coil_axis(pose.quat_wxyz)
        u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(axis, u)
        tilt = self._rng.normal(0.0, tilt_sigma, 2)
        rotvec = tilt[0] * u + tilt[1] * v
        angle = float(np.linalg.norm(rotvec))
        if angle > 0:
            delta = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * rotvec / angle])
            quat = quat_multiply(delta, pose.quat_wxyz)
        else:
            quat = np.asarray(pose.quat_wxyz, dtype=np.float64)
        return SensorPose(
            pos_mm=(float(pos[0]), float(pos[1]), float(pos[2])),
            quat_wxyz=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
        )

    def _maybe_corrupt(self, reply: bytes) -> bytes:
        if self._corrupt_pending <= 0 or len(reply) < 2:
            return reply
        self._corrupt_pending -= 1
        self.counters.corrupted_replies += 1
        damaged = bytearray(reply)
        position = int(self._rng.integers(0, len(reply) - 1))  # keep the final CR
        damaged[position] ^= 1 << int(self._rng.integers(0, 7))
        if damaged[position] == 0x0D:  # a new CR would split the reply in two: flip another bit
            damaged[position] ^= 0x40
        return bytes(damaged)

    _HANDLERS: ClassVar[dict[str, Callable[[AuroraDevice, Command], bytes]]] = {
        "INIT": _init,
        "RESET": _reset,
        "COMM": _comm,
        "APIREV": _apirev,
        "VER": _ver,
        "BEEP": _beep,
        "ECHO": _echo,
        "GET": _get,
        "PHSR": _phsr,
        "PINIT": _pinit,
        "PENA": _pena,
        "PDIS": _pdis,
        "PHF": _phf,
        "TSTART": _tstart,
        "TSTOP": _tstop,
        "BX": _bx,
        "TX": _tx,
    }


class AuroraEmulator:
    """An :class:`AuroraDevice` served on a pseudo-terminal by one thread.

    ``start()`` opens the pty (raw, echo off, before its path is published) and returns the
    path to give a client; with ``link_path`` that is a symlink which survives :meth:`unplug`
    / :meth:`replug` (like ``/dev/serial/by-id/...`` when a USB adapter is pulled and put
    back). ``stop()`` joins the thread and closes every descriptor; it is also the context
    manager's exit. ``pose_source`` is called from the server thread, at most once per frame,
    so it must be quick and safe to call from another thread (e.g. return a pose the bench
    replaces whole). Only the server thread touches the pty while it runs; other threads ask it.
    """

    def __init__(
        self,
        pose_source: PoseSource,
        config: AuroraEmulatorConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        link_path: str | os.PathLike[str] | None = None,
    ) -> None:
        self.device = AuroraDevice(pose_source, config, clock=clock)
        self._link = Path(link_path) if link_path is not None else None
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name = ""
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._requests: list[tuple[Callable[[], None], threading.Event]] = []
        self._requests_lock = threading.Lock()

    @property
    def port(self) -> str:
        """The path a client opens: ``link_path`` if given, else the pty slave."""
        return str(self._link) if self._link is not None else self._slave_name

    @property
    def slave_name(self) -> str:
        """The current ``/dev/pts/N`` (changes on :meth:`replug`)."""
        return self._slave_name

    @property
    def plugged(self) -> bool:
        """False between :meth:`unplug` and :meth:`replug`."""
        return self._master is not None

    def start(self) -> str:
        """Open the pty and start serving; returns :attr:`port`."""
        if self._thread is not None:
            raise RuntimeError("the emulator is already running")
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._open_pty()
        self._thread = threading.Thread(
            target=self._serve, name="labd-aurora-emulator", daemon=True
        )
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop serving, join the thread and close every descriptor; idempotent."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        self._wake()
        thread.join()
        self._close_pty()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def unplug(self) -> None:
        """Pull the USB cable: the pty disappears and clients see the port hang up."""
        self._in_server(self._close_pty)

    def replug(self) -> None:
        """Plug the cable back in: a fresh pty (new slave name) and a power-cycled device."""

        def plug_in() -> None:
            if self._master is None:
                self.device.power_cycle()
                self._open_pty()

        self._in_server(plug_in)

    def __enter__(self) -> AuroraEmulator:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- internals ---------------------------------------------------------------------------

    def _in_server(self, action: Callable[[], None]) -> None:
        if self._thread is None:
            action()
            return
        done = threading.Event()
        with self._requests_lock:
            self._requests.append((action, done))
        self._wake()
        if not done.wait(5.0):
            raise RuntimeError("the emulator's server thread did not respond")

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # raw and no echo before anyone can open it (section 14)
        os.set_blocking(master, False)
        name = os.ttyname(slave)
        if self._link is not None:
            with contextlib.suppress(FileNotFoundError):
                self._link.unlink()
            self._link.symlink_to(name)
        self._master, self._slave, self._slave_name = master, slave, name

    def _close_pty(self) -> None:
        master, slave = self._master, self._slave
        self._master = self._slave = None
        if self._link is not None:
            with contextlib.suppress(FileNotFoundError):
                self._link.unlink()
        # Keeping our slave fd open until now kept reads of the master from failing (EIO)
        # whenever the client closed its end; closing both hangs the client up.
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _serve(self) -> None:
        while not self._stop.is_set():
            master = self._master
            watched = [self._wake_r] if master is None else [self._wake_r, master]
            readable, _, _ = select.select(watched, [], [], 1.0)
            if self._wake_r in readable:
                os.read(self._wake_r, 64)
                self._run_requests()
                continue
            if master is None or master not in readable:
                continue
            try:
                data = os.read(master, 4096)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EIO):
                    continue
                raise
            reply = self.device.receive(data)
            if reply:
                self._write_all(master, reply)

    def _run_requests(self) -> None:
        with self._requests_lock:
            requests, self._requests = self._requests, []
        for action, done in requests:
            try:
                action()
            finally:
                done.set()

    def _write_all(self, fd: int, data: bytes) -> None:
        # A client that stops reading fills the pty; the device then drops the rest of the
        # reply (after 1 s) rather than stall, and never waits past stop().
        view = memoryview(data)
        deadline = time.monotonic() + 1.0
        while view and not self._stop.is_set() and time.monotonic() < deadline:
            try:
                written = os.write(fd, view)
            except BlockingIOError:
                select.select([], [fd], [], 0.05)
                continue
            view = view[written:]
