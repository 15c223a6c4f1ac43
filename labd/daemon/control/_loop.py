"""The control loop and its safety state machine.

One tick (ARCHITECTURE.md): the rig's newest sample -> theta, phi and a filtered thetadot ->
the active law -> pressures by the inverse of (1), limited and slew-limited -> the rig ->
a snapshot for subscribers, the recorder and the 3D view. ``tick`` is synchronous and does
no I/O of its own; ``run`` calls it on absolute deadlines, counts late ticks and skips the
cycles they missed. Commands (arm, e-stop, setpoint...) are methods that act between ticks:
they run on the same event loop, so a tick never sees half a change.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from labd.control import Controller, ControlOutput
from labd.core import Measurement, MeasurementError, Reference
from labd.daemon.control._laws import (
    LoopModel,
    OpenLoopPressures,
    build_controller,
    open_loop_warnings,
    stability_warnings,
)
from labd.daemon.control._timing import RollingStats
from labd.model import (
    Chain,
    ChamberLimits,
    Disturbance,
    attainable_equilibrium,
    bending_moment,
    limited_pressures_for_moment,
    planar_moment_of,
)
from labd.profiles import Profile, max_moment_n_m
from labd.rig import VENTED, Actuation, Rig, RigSample
from labd.runs._snapshot import Snapshot, State

log = logging.getLogger("labd.daemon")

# The loop busy-waits only this last stretch before a deadline; before it, it turns the event
# loop, so a request (an e-stop) waits at most this long plus one tick.
FINAL_SPIN_S = 0.0002
# It sleeps until this long before a deadline (asyncio wakes up to a millisecond late), then
# rehearses the tick if at least REHEARSAL_MIN_S is left (a cold rehearsal takes 0.3-0.6 ms).
WAKE_BEFORE_S = 0.0025
REHEARSAL_MIN_S = 0.0009
# The second, warm rehearsal (about 0.1 ms) starts this long before the deadline.
REHEARSE_AGAIN_S = 0.0005

#: The experiment's gains (Section 4.2: kv = 1, kp = 0.01, km = 20, alpha = 10, n = 3) in SI:
#: the paper's moments are in N mm, so kv and kp scale by 1e-3; km, alpha, n are pure numbers.
DEFAULT_CONTROLLER: tuple[str, dict[str, float]] = (
    "compact", {"kv": 1e-3, "kp": 1e-5, "km": 20.0, "alpha": 10.0, "n": 3.0, "gamma": 0.0})


class _Plan(NamedTuple):
    """One tick's command before it goes to the rig (``Daemon._plan``)."""

    measurement: Measurement
    reference: Reference
    out: ControlOutput
    clamped: bool  # the chamber limits reduced the pressures
    pressures: tuple[float, float, float]  # [bar], within the limits and the slew limit
    slewed: bool


class TransitionRefused(RuntimeError):
    """A command that the present state does not allow; the message says why."""


class SetpointRefused(ValueError):
    """A setpoint outside the profile's safe envelope; nothing changes. ``field`` is the key."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


class Subscriber(Protocol):
    """Anything that takes a snapshot per tick without blocking (recorder, 3D view)."""

    def publish(self, snapshot: Snapshot) -> None:
        """Take the snapshot; must not block or raise."""


@dataclass
class Setpoint:
    """The goal, with an optional linear ramp from ``start_rad`` over ``ramp_s``."""

    theta_rad: float = 0.0
    phi_rad: float = 0.0
    ramp_s: float = 0.0
    start_rad: float = 0.0
    started_s: float = 0.0
    #: What the actuators cannot do about this goal (see ``Daemon.setpoint_warnings``).
    warnings: list[str] = field(default_factory=list)

    def theta_at(self, now_s: float) -> float:
        """The ramped setpoint at ``now_s``."""
        if self.ramp_s <= 0 or now_s >= self.started_s + self.ramp_s:
            return self.theta_rad
        fraction = max(0.0, (now_s - self.started_s) / self.ramp_s)
        return self.start_rad + fraction * (self.theta_rad - self.start_rad)


@dataclass
class Fault:
    """A recorded fault."""

    t: float
    reason: str


class Daemon:
    """The loop, the state machine, and the commands that change them."""

    def __init__(
        self,
        profile: Profile,
        rig: Rig,
        *,
        clock: Callable[[], float] = time.monotonic,
        on_event: Callable[[str, dict[str, Any], str | None], None] | None = None,
    ) -> None:
        self.profile = profile
        self.rig = rig
        self.clock = clock
        self.on_event = on_event
        plant = profile.plant
        self.chain = Chain.of_plant(plant)
        self.period_s = profile.loop.period_s
        p0, p1, p2 = profile.actuation.max_pressure_bar
        self.limits = ChamberLimits((p0, p1, p2))
        self.max_slew_bar_per_s = profile.actuation.max_slew_bar_per_s
        self.c = profile.actuation.moment_per_bar_n_m
        # The safe workspace (profile [envelope]); outside it this many ticks is a FAULT.
        self.envelope_rad = profile.theta_envelope_rad()
        self.envelope_ticks = profile.envelope.fault_after_ticks
        self._outside_ticks = 0
        #: While the input is saturated: kind, since when, requested and applied u (else None).
        self.saturation: dict[str, Any] | None = None
        emulator = profile.emulator
        self.loop_model = LoopModel(
            self.chain, self.period_s,
            regulator_lag_s=emulator.regulator_lag_s if emulator is not None else 0.05,
            theta_dot_cutoff_hz=8.0)
        self._setpoint_warnings_key: tuple[Any, ...] | None = None
        self._setpoint_warnings: list[str] = []
        self._warnings_cache: dict[tuple[int, float], tuple[Controller, list[str]]] = {}
        # Tracker loss is a fault after this many ticks without a fresh, valid sample.
        self.max_missing_ticks = 3
        self.stale_after_s = 3.5 * self.period_s
        self.theta_dot_cutoff_hz = 8.0
        self.arm_timeout_s = 2.0
        self._armed_s = 0.0
        self.state = State.IDLE
        self.fault: str | None = None
        self.faults: list[Fault] = []
        self.setpoint = Setpoint()
        kind, gains = DEFAULT_CONTROLLER
        self.controller: Controller = build_controller(kind, gains, self.chain, full_state=False)
        self.warnings = self._controller_warnings(self.controller, 0.0)
        self.subscribers: list[Subscriber] = []
        self.period_error = RollingStats()
        self.compute = RollingStats()
        #: A simulated plant's step, computed between ticks (``_prepare_plant``) [ms].
        self.plant_step = RollingStats()
        self.latency = RollingStats()
        self.overruns = 0
        self.ticks = 0
        self.vented_monotonic_s: float | None = None  # the last e-stop's vent
        self.started_s = clock()
        self.last: Snapshot | None = None
        self._command = VENTED
        self._u = 0.0
        self._u_applied = 0.0
        self._estimate: float | None = None
        self._u_terms: dict[str, float] = {}
        self._last_sample_s: float | None = None
        self._theta = 0.0
        self._phi = 0.0
        self._theta_dot = 0.0
        self._missing_ticks = 0
        self._last_tick_s: float | None = None
        #: Called by ``run`` after each tick, in the slack before the next deadline (the
        #: control process collects garbage there); exceptions are logged.
        self.slack_work: list[Callable[[], None]] = []
        #: Ticks ``run`` rehearsed (``rehearse``) and ticks it had no time to.
        self.rehearsals = 0
        self.rehearsals_skipped = 0
        self._stop = asyncio.Event()

    @property
    def command(self) -> tuple[float, Actuation]:
        """``(u, actuation)`` as commanded now (a vent shows at once, before the next tick)."""
        return self._u, self._command

    # ----- commands ---------------------------------------------------------------------

    def _event(self, kind: str, detail: dict[str, Any], client: str | None) -> None:
        log.info("%s %s by %s", kind, detail, client or "daemon")
        if self.on_event is not None:
            self.on_event(kind, detail, client)

    def arm(self, client: str | None = None) -> State:
        """IDLE -> ARMED; the loop enters RUNNING once the measured state is fresh."""
        if self.state is not State.IDLE:
            raise TransitionRefused(f"arm needs IDLE, the daemon is {self.state.value}"
                                    + (f" ({self.fault})" if self.fault else ""))
        self.state = State.ARMED
        self._armed_s = self.clock()
        self.rig.request_arm()
        self._event("arm", {}, client)
        return self.state

    def disarm(self, client: str | None = None) -> State:
        """ARMED, RUNNING or FAULT -> IDLE, venting."""
        if self.state not in (State.ARMED, State.RUNNING, State.FAULT):
            raise TransitionRefused(f"disarm needs ARMED, RUNNING or FAULT, the daemon is "
                                    f"{self.state.value}" + (" (reset the e-stop)"
                                                             if self.state is State.ESTOP else ""))
        self._vent_now()
        self.state = State.IDLE
        self.fault = None
        self._event("disarm", {}, client)
        return self.state

    def estop(self, client: str | None = None) -> State:
        """Any state -> ESTOP, venting at once; latched until reset."""
        self._vent_now()
        # CLOCK_MONOTONIC, comparable across processes on this machine: a client can time
        # its request to the vent itself, not only to the reply.
        self.vented_monotonic_s = time.monotonic()
        previous = self.state
        self.state = State.ESTOP
        self._event("estop", {"from": previous.value}, client)
        return self.state

    def reset_estop(self, client: str | None = None) -> State:
        """ESTOP -> IDLE (arming again is a separate, explicit step)."""
        if self.state is not State.ESTOP:
            raise TransitionRefused(f"nothing to reset: the daemon is {self.state.value}")
        self.state = State.IDLE
        self.fault = None
        self._event("estop_reset", {}, client)
        return self.state

    def set_setpoint(self, theta_rad: float, phi_rad: float | None = None,
                     ramp_s: float = 0.0, client: str | None = None) -> Setpoint:
        """A new goal, ramped from the present setpoint over ``ramp_s``.

        Refused (``SetpointRefused``, nothing changes) outside the profile's envelope; a goal
        the actuators cannot hold is accepted with ``warnings`` (also in the event).
        """
        low, high = self.envelope_rad
        if not (math.isfinite(theta_rad) and low <= theta_rad <= high):
            raise SetpointRefused("theta_rad", (
                f"theta_d = {theta_rad:g} rad is outside the profile's safe envelope "
                f"[{low:.3g}, {high:.3g}] rad: holding it would be a FAULT"))
        now = self.clock()
        start = self.setpoint.theta_at(now)
        phi = self.setpoint.phi_rad if phi_rad is None else phi_rad
        setpoint = Setpoint(theta_rad=theta_rad, phi_rad=phi, ramp_s=ramp_s, start_rad=start,
                            started_s=now)
        setpoint.warnings = self.setpoint_warnings(setpoint)
        self.setpoint = setpoint
        # The linearised loop depends on the shape the setpoint asks for.
        self.warnings = self._controller_warnings(self.controller, theta_rad)
        detail: dict[str, Any] = {"theta_rad": theta_rad, "phi_rad": phi, "ramp_s": ramp_s}
        if setpoint.warnings:
            detail["warnings"] = setpoint.warnings
        self._event("setpoint", detail, client)
        return self.setpoint

    def setpoint_warnings(self, setpoint: Setpoint | None = None) -> list[str]:
        """What the chambers cannot do for ``setpoint`` (default: the present one), in words.

        The input that holds theta_d at rest comes from the model's statics, with the
        disturbance the rig is known to carry (simulated and emulated plants) by (21). Below
        0 the chambers would have to pull; above the moment they reach along phi_d, the input
        saturates and theta stops short. Cached per setpoint and disturbance.
        """
        setpoint = setpoint or self.setpoint
        disturbance = self.known_disturbance()
        key = (setpoint.theta_rad, setpoint.phi_rad, disturbance)
        if key == self._setpoint_warnings_key:
            return list(self._setpoint_warnings)
        theta, phi = setpoint.theta_rad, setpoint.phi_rad
        u_max = max_moment_n_m(self.profile.actuation, phi)
        with_load = "" if disturbance is None else f" with the {disturbance.kind} disturbance"
        try:
            needed = attainable_equilibrium(self.chain, theta, 0.0 if disturbance is None
                                            else disturbance.d0, disturbance).u
        except ValueError as exc:
            needed = math.nan
            warnings = [f"theta_d = {theta:.3g} rad: no equilibrium found{with_load} ({exc})"]
        else:
            warnings = []
        n_over_k = self.chain.n / self.chain.stiffness
        if needed < -1e-9:
            warnings.append(
                f"theta_d = {theta:.3g} rad needs a pulling moment (u = {needed:.3g} N m"
                f"{with_load}); the chambers only push (u >= 0): the input will sit at 0")
        elif needed > u_max:
            warnings.append(
                f"theta_d = {theta:.3g} rad needs u = {needed:.3g} N m{with_load}, beyond the "
                f"{u_max:.3g} N m the chambers reach along phi_d = {phi:.3g} rad: the input "
                f"will saturate and theta stop short (near {n_over_k * u_max:.3g} rad unloaded)")
        self._setpoint_warnings_key, self._setpoint_warnings = key, warnings
        return list(warnings)

    def known_disturbance(self) -> Disturbance | None:
        """The disturbance a simulated or emulated plant carries now (``None``: none known)."""
        disturbance: Disturbance | None = getattr(getattr(self.rig, "plant", None),
                                                  "disturbance", None)
        if disturbance is None:
            disturbance = getattr(self.rig, "disturbance", None)
        return disturbance if disturbance is not None and disturbance.kind != "none" else None

    def _controller_warnings(self, controller: Controller, theta_d: float) -> list[str]:
        # A few milliseconds on the loop's thread: once per law and centiradian of setpoint.
        key = (id(controller), round(theta_d, 2))
        cached = self._warnings_cache.get(key)
        if cached is None or cached[0] is not controller:
            if len(self._warnings_cache) > 256:
                self._warnings_cache.clear()
            warnings = stability_warnings(controller, self.chain, self.profile.plant.mass_kg,
                                          loop=self.loop_model, theta_d=round(theta_d, 2))
            cached = (controller, warnings)
            self._warnings_cache[key] = cached
        return list(cached[1])

    def set_controller(self, kind: str, gains: dict[str, float],
                       client: str | None = None, *,
                       settings: dict[str, str] | None = None) -> list[str]:
        """Switch law, gains or settings between ticks; returns the stability warnings.

        Raises ``ControllerRejected`` (nothing changes). While RUNNING the new law starts
        from the measured state and the input being applied (bumplessly, unless a setting
        such as (29)'s ``estimate_start = "zero"`` says otherwise; the limits still apply).
        """
        controller = build_controller(kind, gains, self.chain,
                                      full_state=self.rig.simulated and self.rig.joints > 0,
                                      settings=settings)
        warnings = self._controller_warnings(controller, self.setpoint.theta_rad)
        if self.state is State.RUNNING:
            controller.reset(self._measurement(controller), u_applied=self._u_applied)
        self.controller = controller
        self.warnings = warnings + open_loop_warnings(controller, self.limits)
        self._event("controller", {"kind": kind, "gains": controller.gains(),
                                   "settings": controller.settings(),
                                   "warnings": self.warnings}, client)
        return self.warnings

    def _vent_now(self) -> None:
        try:
            self._command = self.rig.vent()
        except Exception:  # never let a failing vent stop the loop: the board's watchdog vents
            log.exception("venting failed")
            self._command = VENTED
        self._u = 0.0
        self._u_applied = 0.0
        self.saturation = None

    def note_fault(self, reason: str) -> None:
        """Record a fault that happened outside this loop (a restart), without a transition."""
        self.faults.append(Fault(t=self.clock() - self.started_s, reason=reason))
        self._event("fault", {"reason": reason}, None)

    def api_lost(self) -> None:
        """The API process is gone: nobody can press the dashboard's e-stop, so stop actuating."""
        if self.state in (State.ARMED, State.RUNNING):
            self._enter_fault("API process lost: no operator could e-stop; vented")
        else:
            self._event("api_lost", {"state": self.state.value}, None)

    def _enter_fault(self, reason: str) -> None:
        self._vent_now()
        self.state = State.FAULT
        self.fault = reason
        self.faults.append(Fault(t=self.clock() - self.started_s, reason=reason))
        del self.faults[:-50]
        self._event("fault", {"reason": reason}, None)

    # ----- one tick -----------------------------------------------------------------------

    def _measurement(self, controller: Controller | None = None) -> Measurement:
        """What the law (by default the present one) is given.

        The full state only if the law needs it: checking arrays it would not read costs the
        tick numpy calls.
        """
        if not (controller or self.controller).needs_full_state:
            return Measurement(theta=self._theta, theta_dot=self._theta_dot, phi=self._phi)
        sample = self.rig.read()
        q = sample.q if sample is not None else None
        p = sample.p if sample is not None else None
        return Measurement(theta=self._theta, theta_dot=self._theta_dot, phi=self._phi, q=q, p=p)

    def _take_sample(self, now: float) -> tuple[RigSample | None, str | None]:
        """Update theta, phi, thetadot from the newest sample; returns it and any problem."""
        sample = self.rig.read()
        if sample is None:
            return None, "tracker: no sample yet"
        if now - sample.received_s > self.stale_after_s:
            return sample, (f"tracker: no new frame for {1e3 * (now - sample.received_s):.0f} ms"
                            + (f" (frame {sample.frame})" if sample.frame is not None else ""))
        if not sample.valid:
            return sample, f"tracker: {sample.problem or 'sensor not valid'}"
        if not (math.isfinite(sample.theta) and math.isfinite(sample.phi)):
            return sample, "tracker: non-finite angles"
        if sample.received_s != self._last_sample_s:
            if self._last_sample_s is not None:
                dt = sample.received_s - self._last_sample_s
                if dt > 0:
                    raw = (sample.theta - self._theta) / dt
                    a = math.exp(-2 * math.pi * self.theta_dot_cutoff_hz * dt)
                    self._theta_dot = a * self._theta_dot + (1 - a) * raw
            self._last_sample_s = sample.received_s
            self._theta, self._phi = sample.theta, sample.phi
        return sample, None

    def tick(self, now: float, deadline: float | None = None) -> Snapshot:
        """One control period at loop time ``now`` (synchronous)."""
        started = time.perf_counter()
        dt = self.period_s if self._last_tick_s is None else max(now - self._last_tick_s, 1e-6)
        self._last_tick_s = now
        if deadline is not None:
            self.period_error.add(1e3 * max(0.0, now - deadline))
        # A simulated plant is sampled at the tick's scheduled time (the loop computed its
        # motion until then in the slack, ``Rig.prepare``); real devices ignore it.
        self.rig.advance(deadline if deadline is not None else now)
        sample, problem = self._take_sample(now)
        self._missing_ticks = self._missing_ticks + 1 if problem else 0
        device_problem = self.rig.problem()
        if self.state in (State.ARMED, State.RUNNING):
            if device_problem is not None:
                self._enter_fault(device_problem)
            elif problem is not None and self._missing_ticks >= self.max_missing_ticks:
                self._enter_fault(f"{problem} ({self._missing_ticks} ticks)")
        if self.state in (State.ARMED, State.RUNNING) and problem is None:
            self._check_envelope()
        if self.state is State.ARMED:
            if problem is None and self.rig.arm_ready():
                self._start_running()
            elif now - self._armed_s > self.arm_timeout_s:
                self._enter_fault(f"arming: not ready after {self.arm_timeout_s:g} s"
                                  + (f" ({problem})" if problem else " (actuators)"))
        if self.state is State.RUNNING and problem is None:
            self._control(now, dt)
        elif self.state is not State.RUNNING:
            self._vent_now()
            self._u_terms = {}
        # RUNNING with a sample missing for a tick or two: hold the last command.
        compute_ms = 1e3 * (time.perf_counter() - started)
        self.compute.add(compute_ms)
        latency_ms = 0.0
        if sample is not None and self.state is State.RUNNING:
            latency_ms = 1e3 * max(0.0, self.clock() - sample.received_s)
            self.latency.add(latency_ms)
        self.ticks += 1
        snapshot = self._snapshot(now, sample, compute_ms, latency_ms,
                                  1e3 * max(0.0, now - deadline) if deadline else 0.0)
        self.last = snapshot
        self._publish(snapshot)
        return snapshot

    def rehearse(self, now: float) -> None:
        """A dry run of the tick due at ``now``: its arithmetic, with nothing changed or kept.

        Between ticks the other processes on the machine evict the CPU's caches, and a tick
        then pays for every line of code and data it touches (on the shared 2-core machine
        0.5 ms instead of 0.1). ``run`` calls this in the slack just before each deadline:
        the sim rig's plant step on a scratch copy of its state (unless ``Rig.prepare``
        already computed it), then the law, the pressure map and the slew limit on the
        present measurement. Nothing it computes is used: the
        tick does all of it again itself, and its compute time covers all of that.
        """
        try:
            self.rig.rehearse(now)
            if (self.state is State.RUNNING and self._last_tick_s is not None
                    and not isinstance(self.controller, OpenLoopPressures)):
                plan = self._plan(now, max(now - self._last_tick_s, 1e-6))
                if not isinstance(plan, str):  # and the law's state rate, as advance needs
                    u_applied = planar_moment_of(*plan.pressures, self.c, self.setpoint.phi_rad)
                    self.controller.state_rate(self.controller.state, plan.measurement,
                                               plan.reference, u_applied)
        except Exception:  # the tick itself meets any problem, and faults on it
            log.debug("rehearsal failed", exc_info=True)

    def _check_envelope(self) -> None:
        low, high = self.envelope_rad
        if isinstance(self.controller, OpenLoopPressures):
            # Any chamber may push in open loop: theta, signed along phi_d, goes negative by
            # bending away from the plane, as far as the chambers reach either way.
            low = min(low, -high)
        if low <= self._theta <= high:
            self._outside_ticks = 0
            return
        self._outside_ticks += 1
        if self._outside_ticks >= self.envelope_ticks:
            self._outside_ticks = 0
            self._enter_fault(
                f"envelope: theta = {self._theta:.3g} rad outside the safe range "
                f"[{low:.3g}, {high:.3g}] rad for {self.envelope_ticks} ticks (profile "
                "[envelope]; the chambers alone cannot bend it so far: a load, positive "
                "feedback or a bad model?)")

    def _start_running(self) -> None:
        try:
            self.controller.reset(self._measurement(), u_applied=0.0)
        except MeasurementError as exc:
            self._enter_fault(f"arming: {exc}")
            return
        self.state = State.RUNNING
        self._event("running", {}, None)

    def _control(self, now: float, dt: float) -> None:
        if isinstance(self.controller, OpenLoopPressures):  # identification (issue 16)
            self._open_loop(dt)
            return
        plan = self._plan(now, dt)
        if isinstance(plan, str):
            self._enter_fault(plan)
            return
        measurement, reference, out, clamped, pressures, slewed = plan
        try:
            self._command = self.rig.actuate(pressures)
        except ValueError as exc:
            self._enter_fault(f"actuation: {exc}")
            return
        # The moment the commanded pressures make along phi_d: what the law gets back, so no
        # integrator or estimate winds up on a request the chambers could not meet.
        u_applied = planar_moment_of(*self._command.pressures_bar, self.c, self.setpoint.phi_rad)
        self.controller.advance(dt, measurement, reference, u_applied)
        self._u = out.u
        self._u_applied = u_applied
        self._u_terms = out.terms
        self._estimate = out.estimate
        self._note_saturation(now, out.u, sum(out.terms.values()) if out.terms else out.u,
                              u_applied, out.saturated, clamped, slewed)

    def _plan(self, now: float, dt: float) -> _Plan | str:
        """The tick's law, pressure map and slew limit: the command, or a fault's reason.

        Changes nothing (``rehearse`` runs it too).
        """
        reference = Reference(theta_d=self.setpoint.theta_at(now))
        measurement = self._measurement()
        try:
            out = self.controller.propose(measurement, reference)
        except MeasurementError as exc:
            return f"controller: {exc}"
        if not math.isfinite(out.u):
            return f"controller: non-finite command u = {out.u}"
        try:
            pressures, clamped = limited_pressures_for_moment(out.u, self.setpoint.phi_rad, self.c,
                                                              self.limits)
        except ValueError as exc:  # a finite u so large that the inverse of (1) overflows
            return f"pressure map: {exc} (u = {out.u:.3g} N m)"
        slewed = False
        if self.max_slew_bar_per_s is not None:
            # On floats: numpy's small calls cost most with the caches cold (the same
            # arithmetic as np.clip in float64).
            step = self.max_slew_bar_per_s * dt
            w0, w1, w2 = pressures
            b0, b1, b2 = self._command.pressures_bar
            pressures = (min(max(w0, b0 - step), b0 + step), min(max(w1, b1 - step), b1 + step),
                         min(max(w2, b2 - step), b2 + step))
            slewed = (abs(pressures[0] - w0) > 1e-12 or abs(pressures[1] - w1) > 1e-12
                      or abs(pressures[2] - w2) > 1e-12)
        if not (math.isfinite(pressures[0]) and math.isfinite(pressures[1])
                and math.isfinite(pressures[2])):
            return f"pressure map: non-finite pressures {list(pressures)}"
        return _Plan(measurement, reference, out, clamped, pressures, slewed)

    def _note_saturation(self, now: float, u: float, unlimited: float, applied: float,
                         law_limited: bool, pressure_limited: bool, slewed: bool) -> None:
        if pressure_limited and not law_limited and u > 0:
            kind = "pressure limit"
        elif law_limited and unlimited < u:
            kind = "u >= 0"  # the law asks the chambers to pull
        elif law_limited:
            kind = "law's output limit"
        elif slewed:
            kind = "slew limit"
        else:
            self.saturation = None
            return
        since = (self.saturation["since_s"] if self.saturation is not None
                 and self.saturation["kind"] == kind else now - self.started_s)
        self.saturation = {"kind": kind, "since_s": since, "requested_u": unlimited,
                           "applied_u": applied}

    def _open_loop(self, dt: float) -> None:
        """The identification's mode: the law's fixed pressures, slew-limited, no feedback."""
        assert isinstance(self.controller, OpenLoopPressures)
        pressures = self.controller.pressures_within(self.limits)
        if self.max_slew_bar_per_s is not None:
            previous = np.asarray(self._command.pressures_bar)
            step = self.max_slew_bar_per_s * dt
            pressures = np.clip(pressures, previous - step, previous + step)
        try:
            self._command = self.rig.actuate(pressures)
        except ValueError as exc:
            self._enter_fault(f"actuation: {exc}")
            return
        self._u = bending_moment(np.asarray(self._command.pressures_bar), self.c).u
        self._u_applied = self._u
        self._u_terms, self._estimate = {}, None
        self.saturation = None

    def _snapshot(self, now: float, sample: RigSample | None, compute_ms: float,
                  latency_ms: float, period_error_ms: float) -> Snapshot:
        q = None
        if sample is not None and sample.q is not None:
            q = tuple(float(x) for x in sample.q)
        estimate_kind = {"compact": "mean", "energy_shaping": "d0", "pid": "integral"}
        return Snapshot(
            t=now - self.started_s, tick=self.ticks, state=self.state,
            theta=self._theta, theta_d=self.setpoint.theta_at(now), theta_dot=self._theta_dot,
            phi=self._phi, phi_d=self.setpoint.phi_rad, u=self._u, u_terms=dict(self._u_terms),
            pressures_bar=self._command.pressures_bar, voltages_v=self._command.voltages_v,
            estimate=self._estimate, estimate_kind=estimate_kind.get(self.controller.kind),
            controller=self.controller.kind, q=q, disturbance=self.disturbance_kind(),
            period_error_ms=period_error_ms, compute_ms=compute_ms, latency_ms=latency_ms,
            fault=self.fault, simulated=self.rig.simulated,
            measured_pressures_bar=self.rig.measured_pressures_bar(),
            u_applied=self._u_applied,
            saturation=None if self.saturation is None else str(self.saturation["kind"]),
        )

    def disturbance_kind(self) -> str:
        """The simulated or emulated disturbance's kind ("none" on real rigs)."""
        disturbance = self.known_disturbance()
        return disturbance.kind if disturbance is not None else "none"

    def envelope_json(self) -> dict[str, Any]:
        """The safe range and how long theta has been outside it, for the status."""
        low, high = self.envelope_rad
        return {"theta_min_rad": low, "theta_max_rad": high,
                "fault_after_ticks": self.envelope_ticks, "outside_ticks": self._outside_ticks}

    def _publish(self, snapshot: Snapshot) -> None:
        for subscriber in self.subscribers:
            try:
                subscriber.publish(snapshot)
            except Exception:  # a viewer's bug must never stop the loop
                log.exception("subscriber %r failed", subscriber)

    # ----- the loop -----------------------------------------------------------------------

    async def run(self) -> None:
        """Tick on absolute deadlines until ``stop``; late ticks skip the missed cycles."""
        period = self.period_s
        deadline = self.clock() + period
        while not self._stop.is_set():
            remaining = deadline - self.clock()
            # asyncio wakes up to a millisecond late; sleep short of the deadline, rehearse
            # the tick (warming the caches), then turn the event loop until just before the
            # deadline (an e-stop arriving now is served now, not after a spin and a tick),
            # then spin.
            if remaining > WAKE_BEFORE_S:
                await asyncio.sleep(remaining - WAKE_BEFORE_S)
            else:
                await asyncio.sleep(0)
            if deadline - self.clock() >= REHEARSAL_MIN_S:
                self.rehearse(deadline)
                self.rehearsals += 1
                # Once more just before the deadline, now warm and quick: the event loop's
                # turns meanwhile have pushed some of it out of the nearest caches.
                while self.clock() < deadline - REHEARSE_AGAIN_S:
                    await asyncio.sleep(0)
                if deadline - self.clock() > REHEARSE_AGAIN_S - FINAL_SPIN_S:
                    self.rehearse(deadline)  # unless a turn of the event loop took too long
            else:
                self.rehearsals_skipped += 1
            while self.clock() < deadline - FINAL_SPIN_S:
                await asyncio.sleep(0)
            while self.clock() < deadline:
                pass
            now = self.clock()
            late = now - deadline
            if late > period:
                missed = math.floor(late / period)
                self.overruns += missed
                deadline += missed * period
                # In the run record: a gap in the samples' times then explains itself.
                self._event("overrun", {"missed_ticks": missed, "late_ms": round(1e3 * late, 1)},
                            None)
            try:
                self.tick(now, deadline)
            except Exception as exc:  # a bug in a tick is a fault, never a dead loop
                log.exception("tick failed")
                self._enter_fault(f"internal error in the control tick: {exc!r}")
            self._prepare_plant(deadline + period)
            for work in self.slack_work:
                try:
                    work()
                except Exception:
                    log.exception("work between ticks failed")
            deadline += period

    def _prepare_plant(self, until: float) -> None:
        """A simulated plant's motion until the next tick, computed now, between ticks.

        The bench's robot moves between ticks by itself; the sim rig's plant moves here,
        under the command the tick just wrote, so the tick's compute time is the daemon's
        own work, as on the bench. Its cost is kept apart (``plant_step``).
        """
        started = time.perf_counter()
        try:
            computed = self.rig.prepare(until)
        except Exception:  # the tick's own step meets any problem, and faults on it
            log.exception("the plant's step between ticks failed")
            return
        if computed:
            self.plant_step.add(1e3 * (time.perf_counter() - started))

    def stop(self) -> None:
        """Ask ``run`` to return after the present tick; vent."""
        self._stop.set()
        self._vent_now()
