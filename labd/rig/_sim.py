"""The simulated rig: the plant stepped in the loop, with regulator lag and tracker noise.

The regulators are first-order lags on the chamber pressures (the bench's Hoerbiger
regulators take tens of milliseconds); the pressures make the bending moment through (1)
projected on the plant's bending plane. The plant is planar: the component of the chambers'
bending vector across that plane is dropped. Noise on theta models the tracker's 0.2 degrees.
"""

from __future__ import annotations

import math

import numpy as np

from labd.hardware import RegulatorCalibration
from labd.model import Chain, Disturbance, Vector, planar_moment
from labd.plant import Plant
from labd.rig._base import VENTED, Actuation, Rig, RigSample, as_triple

#: A joint bent further than this is a model pushed past its range, not a manipulator [rad].
_MAX_JOINT_RAD = 2 * math.pi
#: After a stall the plant catches up at most this much at once [s].
_MAX_CATCH_UP_S = 0.1


def _plant(chain: Chain, disturbance: Disturbance | None) -> Plant:
    # rtol 1e-3: theta within about 2e-6 rad of a tight solve, a thousandth of the tracker's
    # noise, at a fifth of the cost of rtol 1e-6 (the tip link's light mode is resolved).
    plant = Plant(chain, disturbance, integrator="rodas3", max_step_s=0.05, rtol=1e-3, atol=1e-5)
    plant.joint_limit_rad = _MAX_JOINT_RAD  # the kernel stops there, checked with no numpy
    return plant


class SimRig(Rig):
    """A :class:`Plant` driven by lagged chamber pressures, measured with noise."""

    simulated = True

    def __init__(
        self,
        chain: Chain,
        *,
        moment_per_bar_n_m: float,
        regulator_lag_s: float = 0.05,
        noise_deg_rms: float = 0.0,
        bending_plane_rad: float = 0.0,
        disturbance: Disturbance | None = None,
        seed: int | None = None,
        start_s: float = 0.0,
        regulators: RegulatorCalibration | None = None,
    ) -> None:
        # Volts are only reported here (no board); nominal regulators when the profile has none.
        self.regulators = regulators if regulators is not None else RegulatorCalibration.nominal()
        # The compiled, error-controlled Rodas3 integrates the regulators' lag with the plant:
        # one call per tick (tens of microseconds) instead of ten ROS2 steps (milliseconds).
        self.plant = _plant(chain, disturbance)
        self.joints = chain.n
        self.c = moment_per_bar_n_m
        self.lag_s = regulator_lag_s
        self.noise_rad = math.radians(noise_deg_rms)
        self.plane = bending_plane_rad
        # (1) projected on the plane is linear in the pressures: u = this . P [N m].
        self._moment_per_bar = np.array(
            [planar_moment(np.eye(3)[i], moment_per_bar_n_m, bending_plane_rad) for i in range(3)])
        self._rng = np.random.default_rng(seed)
        self._target = np.zeros(3)
        self._pressures = np.zeros(3)
        self._last_s = start_s
        self._started_s = start_s
        self._sample: RigSample | None = None
        self._diverged: str | None = None
        self._measure(start_s)

    @property
    def pressures_bar(self) -> Vector:
        """The chambers' present pressures [bar] (behind the command by the lag)."""
        return self._pressures.copy()

    def plant_time_s(self, now_s: float) -> float:
        """The loop clock reading ``now_s`` in plant time (the plant starts at 0)."""
        return now_s - self._started_s

    def set_disturbance(self, disturbance: Disturbance) -> None:
        """Attach or remove a disturbance; its onset is in plant time."""
        self.plant.set_disturbance(disturbance)

    def advance(self, now_s: float) -> None:
        """Step the plant from the last call to ``now_s`` with the pressures held per sub-step."""
        span = min(now_s - self._last_s, _MAX_CATCH_UP_S)
        if span <= 0:
            return
        try:
            if self.lag_s > 0:
                # (1) is linear in the pressures, so the moment relaxes with their lag.
                u_now = float(self._moment_per_bar @ self._pressures)
                u_target = float(self._moment_per_bar @ self._target)
                self.plant.step_lagged(u_now, u_target, self.lag_s, span)
                decay = math.exp(-span / self.lag_s)
                self._pressures = self._target + (self._pressures - self._target) * decay
            else:
                self._pressures = self._target.copy()
                self.plant.step(float(self._moment_per_bar @ self._pressures), span)
            # The kernel refuses non-finite states and joints past _MAX_JOINT_RAD.
            diverged = False
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            diverged = True
        if diverged:
            # A model driven far outside its range (a huge disturbance): numbers, not physics.
            # Start again from rest, so removing the disturbance and re-arming works.
            self._diverged = (f"simulated plant diverged under the {self.plant.disturbance.kind}"
                              " disturbance; reset to rest")
            self.plant = _plant(self.plant.chain, self.plant.disturbance)
        self._last_s = now_s
        self._measure(now_s)

    def _measure(self, now_s: float) -> None:
        noise = float(self._rng.normal(0.0, self.noise_rad)) if self.noise_rad > 0 else 0.0
        self._sample = RigSample(
            received_s=now_s, theta=self.plant.theta + noise, phi=self.plane,
            q=self.plant.q, p=self.plant.p,
        )

    def _out_of_range(self) -> bool:
        q, p = self.plant.q, self.plant.p
        finite = bool(np.all(np.isfinite(q)) and np.all(np.isfinite(p)))
        return not finite or float(np.max(np.abs(q))) > _MAX_JOINT_RAD

    def problem(self) -> str | None:
        """The plant diverged (until the next arm)."""
        return self._diverged

    def request_arm(self) -> None:
        """Arming starts from the plant as it is now, or from rest if it left its range."""
        if self._out_of_range():
            self.plant = _plant(self.plant.chain, self.plant.disturbance)
        self._diverged = None

    def read(self) -> RigSample | None:
        """The sample taken at the end of the last ``advance``."""
        return self._sample

    def actuate(self, pressures_bar: Vector) -> Actuation:
        """Set the regulators' targets."""
        self._target = np.clip(np.asarray(pressures_bar, dtype=np.float64), 0.0, None)
        return Actuation(as_triple(self._target), as_triple(self.regulators.volts(self._target)))

    def vent(self) -> Actuation:
        """Targets to zero; the chambers empty with the regulators' lag."""
        self._target = np.zeros(3)
        return VENTED
