"""The emulated bench: a simulated plant in real time, moved by the board, seen by the tracker.

One thread steps the plant with absolute deadlines. Each step reads the chamber pressures the
board emulator's regulators have reached (first-order lag behind the voltages), turns them into
the bending moment with (1) projected on the plant's bending plane, holds that moment over the
step, and publishes the tip's sensor pose, which the Aurora emulator samples at 40 Hz.

The plant is planar: it bends in the fixed plane ``bending_plane_rad``; the part of the chambers'
bending vector across that plane is dropped. The tip pose is the planar tip rotated into that
plane about the base's ``z_B`` axis, then placed in the field generator frame by ``base``.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from labd.emulators._aurora import (
    AuroraEmulator,
    AuroraEmulatorConfig,
    SensorPose,
    sensor_pose_from_bending,
)
from labd.emulators._board import BenchBoard, BoardEmulator, monitor_bar_per_v
from labd.emulators._firmware import FirmwareBoard
from labd.hardware import RegulatorCalibration
from labd.model import (
    BaseFrame,
    Chain,
    Disturbance,
    DisturbanceKind,
    Mounting,
    Vector,
    planar_moment,
    quat_to_matrix,
)
from labd.plant import Plant
from labd.profiles import Profile

#: Longest interval one step integrates: after a stall the plant does not leap ahead.
MAX_CATCH_UP_S = 0.1


#: The emulated bench's Aurora latencies, as a fraction of the real unit's.
BENCH_TRACKER_TIME_SCALE = 0.05


@dataclass(frozen=True)
class BenchPorts:
    """Where a client finds the emulated devices (pty slave paths)."""

    tracker: str
    board: str

    def to_json(self) -> str:
        """One JSON line, as ``labd emulate`` prints it."""
        return json.dumps({"tracker": self.tracker, "board": self.board})


@dataclass(frozen=True)
class BenchState:
    """The bench after its latest step.

    Attributes:
        t: plant time [s] (starts at 0 when the bench starts).
        theta: tip rotation [rad]; theta_dot: its rate [rad/s].
        u: bending moment held over the step [N m].
        pressures_bar: chamber pressures ``(P0, P1, P2)`` [bar], shape (3,).
        steps: steps taken; late_steps: deadlines missed (their cycles were skipped).
    """

    t: float
    theta: float
    theta_dot: float
    u: float
    pressures_bar: Vector
    steps: int
    late_steps: int


class Bench:
    """The whole emulated bench: plant, board emulator and Aurora emulator, run together.

    Args:
        plant: the simulated manipulator.
        board: the board emulator whose regulators pressurise the chambers.
        moment_per_bar_n_m: ``c`` of (1) [N m/bar].
        tracker_config: noise, volume and identity of the emulated Aurora.
        base: the manipulator's base frame in the tracker's frame.
        bending_plane_rad: the plane ``phi`` the planar plant bends in.
        step_s: period of the plant steps [s].
        clock: monotonic time [s], shared with the board emulator.
        chamber_of_output: the chamber each board output's regulator feeds (a tube
            swapped on the bench: ``(1, 0, 2)``).
    """

    def __init__(
        self,
        plant: Plant,
        board: BenchBoard,
        *,
        moment_per_bar_n_m: float,
        tracker_config: AuroraEmulatorConfig | None = None,
        base: BaseFrame | None = None,
        bending_plane_rad: float = 0.0,
        step_s: float = 0.005,
        clock: Callable[[], float] = time.monotonic,
        chamber_of_output: tuple[int, int, int] = (0, 1, 2),
    ) -> None:
        if not (math.isfinite(step_s) and step_s > 0):
            raise ValueError(f"step_s must be positive, got {step_s}")
        if sorted(chamber_of_output) != [0, 1, 2]:
            raise ValueError(f"chamber_of_output {chamber_of_output} is not a permutation")
        self.chamber_of_output = chamber_of_output
        self.plant = plant
        self.board = board
        self.tracker = AuroraEmulator(self.pose, tracker_config, clock=clock)
        self.moment_per_bar_n_m = moment_per_bar_n_m
        self.base = base or BaseFrame()
        self.bending_plane_rad = bending_plane_rad
        self.step_s = step_s
        self._clock = clock
        self._pose = self._sensor_pose()
        self._state = BenchState(0.0, 0.0, 0.0, 0.0, np.zeros(3), 0, 0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_step_at = clock()
        self._plant_lock = threading.Lock()  # a disturbance set between two steps, not in one
        #: Set when the plant was pushed out of its range and restarted from rest (in words).
        self.diverged: str | None = None

    @classmethod
    def from_profile(
        cls, profile: Profile, *, clock: Callable[[], float] = time.monotonic
    ) -> Bench:
        """Build the bench an ``emulated`` profile describes."""
        emulator, regulators = profile.emulator, profile.regulators
        if emulator is None or regulators is None:
            raise ValueError(f"profile {profile.name!r} has no [emulator] or [regulators] table")
        plant_profile = profile.plant
        chain = Chain.paper(
            plant_profile.joints,
            length=plant_profile.length_m,
            mass=plant_profile.mass_kg,
            stiffness=plant_profile.stiffness_n_m_per_rad,
            damping=plant_profile.damping_n_m_s_per_rad,
        )
        d = emulator.disturbance
        plant = Plant(chain, Disturbance(d.kind, d.value, d.onset_s, d.mounting))
        monitors = monitor_bar_per_v(profile)
        board: BenchBoard
        if emulator.board == "firmware":  # the firmware's host build: firmware in the loop
            board = FirmwareBoard(
                RegulatorCalibration.from_profile(regulators),
                regulator_lag_s=emulator.regulator_lag_s,
                monitor_bar_per_v=monitors,
                binary=emulator.firmware_binary,
                clock=clock,
            )
        else:
            board = BoardEmulator(
                RegulatorCalibration.from_profile(regulators),
                regulator_lag_s=emulator.regulator_lag_s,
                monitor_bar_per_v=monitors,
                clock=clock,
            )
        tracker_config = AuroraEmulatorConfig(
            pos_noise_mm=emulator.tracker_noise_mm_rms,
            angle_noise_deg=emulator.tracker_noise_deg_rms,
            seed=0 if emulator.seed is None else emulator.seed,
            # The daemon's tests start this bench many times: its Aurora's INIT, PINIT, TSTART
            # and resets run at a twentieth of their real time (tests/hardware covers both).
            time_scale=BENCH_TRACKER_TIME_SCALE,
        )
        base = BaseFrame(
            rotation_fb=quat_to_matrix(emulator.base_quat_wxyz),
            origin_mm=np.asarray(emulator.base_position_mm),
        )
        return cls(
            plant,
            board,
            moment_per_bar_n_m=profile.actuation.moment_per_bar_n_m,
            tracker_config=tracker_config,
            base=base,
            bending_plane_rad=emulator.bending_plane_rad,
            step_s=emulator.plant_step_s,
            clock=clock,
            chamber_of_output=emulator.chamber_of_output,
        )

    @property
    def ports(self) -> BenchPorts:
        """The pty paths of the tracker and the board (empty before :meth:`start`)."""
        return BenchPorts(tracker=self.tracker.port, board=self.board.port)

    @property
    def state(self) -> BenchState:
        """The bench after its latest step."""
        return self._state

    def pose(self) -> SensorPose | None:
        """Return the sensor's true pose now: the Aurora emulator's pose source (any thread)."""
        return self._pose

    def set_disturbance(self, kind: DisturbanceKind, value: float, onset_in_s: float = 0.0,
                        mounting: Mounting = "up") -> Disturbance:
        """Attach (or, with ``"none"``, remove) a disturbance acting ``onset_in_s`` from now.

        A tip mass ``m`` is ``tip_force`` with ``value = -m g`` (the robot pointing up).
        Raises ``ValueError`` for a disturbance the model refuses. Any thread.
        """
        with self._plant_lock:
            disturbance = Disturbance(kind, value, self.plant.t + onset_in_s, mounting)
            self.plant.set_disturbance(disturbance)
        return disturbance

    def step(self, dt: float) -> None:
        """Advance the plant ``dt`` seconds under the chambers' current pressures."""
        outputs = self.board.pressures_bar()
        pressures = np.zeros(3)
        pressures[list(self.chamber_of_output)] = outputs  # output k feeds chamber_of_output[k]
        u = planar_moment(pressures, self.moment_per_bar_n_m, self.bending_plane_rad)
        with self._plant_lock:
            try:
                with np.errstate(all="ignore"):
                    self.plant.step(u, dt)
                out_of_range = not (np.all(np.isfinite(self.plant.q))
                                    and float(np.max(np.abs(self.plant.q))) <= 2 * math.pi)
            except (ValueError, FloatingPointError, np.linalg.LinAlgError):
                out_of_range = True
            if out_of_range:
                # A model pushed far outside its range (a huge load): numbers, not physics.
                self.diverged = (f"plant diverged under the {self.plant.disturbance.kind} "
                                 "disturbance; restarted from rest")
                self.plant = Plant(self.plant.chain, self.plant.disturbance)
        self._pose = self._sensor_pose()
        previous = self._state
        self._state = BenchState(
            t=self.plant.t,
            theta=self.plant.theta,
            theta_dot=self.plant.theta_dot,
            u=u,
            pressures_bar=pressures,
            steps=previous.steps + 1,
            late_steps=previous.late_steps,
        )

    def start(self) -> BenchPorts:
        """Open both ptys and start stepping the plant in real time; returns the ports."""
        if self._thread is not None:
            raise RuntimeError("the bench is already running")
        self.board.start()
        try:
            self.tracker.start()
        except BaseException:
            self.board.stop()
            raise
        self._stop.clear()
        self._last_step_at = self._clock()
        self._thread = threading.Thread(target=self._run, name="labd-bench-plant", daemon=True)
        self._thread.start()
        return self.ports

    def stop(self) -> None:
        """Stop stepping and close both emulators; idempotent."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join()
        self.tracker.stop()
        self.board.stop()

    def __enter__(self) -> Bench:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- internals ---------------------------------------------------------------------------

    def _run(self) -> None:
        deadline = self._last_step_at
        while True:
            deadline += self.step_s
            # The stop event doubles as the timer: it wakes at the deadline or on stop().
            if self._stop.wait(max(0.0, deadline - self._clock())):
                return
            now = self._clock()
            if now - deadline > self.step_s:
                # Late: skip the missed cycles rather than run them in a burst.
                missed = math.floor((now - deadline) / self.step_s)
                deadline += missed * self.step_s
                self._count_late(missed)
            dt = min(now - self._last_step_at, MAX_CATCH_UP_S)
            self._last_step_at = now
            if dt > 0:
                self.step(dt)

    def _count_late(self, missed: int) -> None:
        state = self._state
        self._state = BenchState(
            state.t, state.theta, state.theta_dot, state.u, state.pressures_bar,
            state.steps, state.late_steps + missed,
        )  # fmt: skip

    def _sensor_pose(self) -> SensorPose:
        x_m, y_m = self.plant.tip()
        plane = self.bending_plane_rad
        tip_b_mm = (1000.0 * x_m * math.cos(plane), 1000.0 * x_m * math.sin(plane), 1000.0 * y_m)
        return sensor_pose_from_bending(self.plant.theta, plane, tip_b_mm, self.base)
