"""The paper's identification of a prototype, as arithmetic on recorded open-loop runs.

Model (EQUATIONS.md sections 1, 2 and 8): the chain of n joints, each with stiffness k and
damping D0, driven by the moment ``u`` that (1) makes along the bending plane of the
chambers' actual pressures, which follow the commanded ones through the regulators'
first-order lag. Hence:

- statics (pressures held until settled): ``theta = (n c / k) x``, with ``x`` [bar] the
  projection of ``sum_i P_i e_i`` on the measured bending plane (for one chamber on a robot
  that bends freely, its pressure): the slope gives ``c = moment_per_bar_n_m`` once ``k`` is
  known, as the paper reads k off its linear theta-vs-pressure statics up to 2.5 bar;
- steps (the paper's 1 bar per chamber): ``M(0) q'' + D0 q' + k q = u 1`` with
  ``n u = slope k r`` behind the regulator lag ``tau_r r' = x - r``, fitted (D0, and tau_r
  unless given) to every sample of the run by least squares on the model's exact ZOH
  response to the recorded commands. The paper evaluates ``D0 = (n u - k theta) / thetadot``
  at the maximum velocity, inertia neglected; on the prototype's scale (its slowest mode
  near 16 Hz, lightly damped) read by a 40 Hz tracker behind tens of milliseconds of
  regulator lag, that neglect costs several percent, and so did a single lumped inertia (the
  response's shape is what tells the regulators' lag from the damping). M is the chain's at
  rest, from the profile's length and mass (a ruler and a scale); its change with the bend
  (3 % at 0.9 rad) moves D0 by about 0.1 %.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from labd.model import CHAMBER_DIRECTIONS, Chain, mass_matrix

__all__ = ["Plateau", "StaticsFit", "StepFit", "fit_statics", "fit_steps", "plateaus"]

Rows = Sequence[dict[str, float]]


def _command(row: dict[str, float]) -> tuple[float, float, float]:
    return (round(row["pressures_bar.0"], 9), round(row["pressures_bar.1"], 9),
            round(row["pressures_bar.2"], 9))


def _drive(pressures: Sequence[float], phi: float) -> float:
    """``x``: ``sum_i P_i e_i`` [bar] projected on the bending plane ``phi``."""
    b = np.asarray(pressures, dtype=np.float64) @ CHAMBER_DIRECTIONS
    return float(b[0] * math.cos(phi) + b[1] * math.sin(phi))


@dataclass(frozen=True)
class Plateau:
    """Consecutive rows with one commanded pressure triple: rows ``[start, stop)``."""

    start: int
    stop: int
    pressures_bar: tuple[float, float, float]


def plateaus(rows: Rows) -> list[Plateau]:
    """The run cut where the commanded pressures change (slew ramps make short plateaus)."""
    found: list[Plateau] = []
    start = 0
    for i in range(1, len(rows) + 1):
        if i == len(rows) or _command(rows[i]) != _command(rows[start]):
            found.append(Plateau(start, i, _command(rows[start])))
            start = i
    return found


@dataclass(frozen=True)
class StaticsFit:
    """``theta = slope x + intercept`` over the settled plateaus (residuals in rad)."""

    slope_rad_per_bar: float
    intercept_rad: float
    points: list[dict[str, float]]
    chamber_slopes_rad_per_bar: list[float | None]

    @property
    def rms_residual_rad(self) -> float:
        """The fit's root-mean-square residual."""
        return math.sqrt(float(np.mean([p["residual_rad"] ** 2 for p in self.points])))


def fit_statics(rows: Rows, settle_s: float) -> StaticsFit:
    """Fit the statics of a run of held pressures; each plateau is read after ``settle_s``."""
    xs, thetas, points = [], [], []
    for plateau in plateaus(rows):
        t0 = rows[plateau.start]["t"]
        settled = [r for r in rows[plateau.start:plateau.stop] if r["t"] >= t0 + settle_s]
        if len(settled) < 3:
            continue
        theta = float(np.mean([r["theta"] for r in settled]))
        phi = float(np.mean([r["phi"] for r in settled]))
        x = _drive(plateau.pressures_bar, phi)
        xs.append(x)
        thetas.append(theta)
        pressed = [i for i, p in enumerate(plateau.pressures_bar) if p > 0]
        points.append({"chamber": float(pressed[0]) if len(pressed) == 1 else math.nan,
                       "pressure_bar": max(plateau.pressures_bar), "drive_bar": x,
                       "theta_rad": theta})
    if len({round(x, 6) for x in xs}) < 2:
        raise ValueError("the statics need settled plateaus at two pressures at least")
    slope, intercept = np.polyfit(xs, thetas, 1)
    for point in points:
        point["residual_rad"] = point["theta_rad"] - (slope * point["drive_bar"] + intercept)
    chamber_slopes: list[float | None] = []
    for chamber in range(3):
        mine = [p for p in points if p["chamber"] == chamber or p["pressure_bar"] == 0]
        spread = {round(p["drive_bar"], 6) for p in mine}
        chamber_slopes.append(float(np.polyfit([p["drive_bar"] for p in mine],
                                               [p["theta_rad"] for p in mine], 1)[0])
                              if len(spread) >= 2 else None)
    return StaticsFit(float(slope), float(intercept), points, chamber_slopes)


@dataclass(frozen=True)
class StepFit:
    """The step responses' time constants and how well the model follows them."""

    time_constant_s: float
    regulator_lag_s: float
    regulator_lag_fitted: bool
    steps: int
    rms_residual_rad: float
    damping_standard_error: float  # [N m s/rad], from the residuals' scatter


@dataclass(frozen=True)
class _Trajectory:
    times: np.ndarray  # sample times from the run's first tick [s]
    drives: np.ndarray  # x per tick, held until the next [bar]
    theta: np.ndarray  # measured [rad]


def _trajectory(rows: Rows, settle_s: float) -> tuple[_Trajectory, int]:
    """The whole run as one response to its held commands, and the number of steps in it.

    One trajectory, not a window per step: a window's start is never assumed settled, so a
    regulator slower than the holds (or a step cut short) is followed as it really went. The
    drive needs the bending plane, read where the chambers hold a pressure; each pattern of
    pressed chambers keeps the plane of its long plateaus (at 0 bar the drive is 0 anyway).
    """
    cut = plateaus(rows)
    planes: dict[tuple[bool, ...], list[float]] = {}
    for plateau in cut:
        if max(plateau.pressures_bar) > 0 and \
                rows[plateau.stop - 1]["t"] - rows[plateau.start]["t"] >= settle_s:
            held = rows[plateau.start:plateau.stop]
            planes.setdefault(tuple(p > 0 for p in plateau.pressures_bar), []).extend(
                r["phi"] for r in held[len(held) // 2:])
    plane = {pattern: float(np.mean(phis)) for pattern, phis in planes.items()}
    steps = sum(1 for before, after in itertools.pairwise(cut)
                if max(before.pressures_bar) == 0 < max(after.pressures_bar)
                or max(after.pressures_bar) == 0 < max(before.pressures_bar))
    if not plane or steps == 0:
        raise ValueError("no pressure steps with settled plateaus in the run")
    drives = []
    for row in rows:
        command = _command(row)
        pattern = tuple(p > 0 for p in command)
        phi = plane.get(pattern, next(iter(plane.values())))
        drives.append(_drive(command, phi) if any(pattern) else 0.0)
    t0 = rows[0]["t"]
    return _Trajectory(times=np.array([r["t"] - t0 for r in rows]), drives=np.array(drives),
                       theta=np.array([r["theta"] for r in rows])), steps


def _response(run: _Trajectory, slope: float, intercept: float, chain: Chain,
              damping: float, tau_r: float) -> np.ndarray:
    """The chain's theta at the run's sample times, driven by its held commands (exact ZOH).

    State ``(r, q, q')`` with inputs ``x`` held per tick: one matrix exponential per distinct
    tick length (to 0.1 ms; the loop's jitter is far below), then products. The run starts
    from rest (the identification vents and waits before its first step).
    """
    n, k = chain.n, chain.stiffness
    m_inv = np.linalg.inv(mass_matrix(chain, np.zeros(n)))
    size = 1 + 2 * n
    augmented = np.zeros((size + 1, size + 1))  # [[A, B], [0, 0]]
    augmented[0, 0], augmented[0, size] = -1.0 / tau_r, 1.0 / tau_r
    augmented[1:1 + n, 1 + n:size] = np.eye(n)
    augmented[1 + n:size, 0] = m_inv @ np.ones(n) * (slope * k / n)
    augmented[1 + n:size, 1:1 + n] = -k * m_inv
    augmented[1 + n:size, 1 + n:size] = -damping * m_inv
    steps: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    predicted = np.empty_like(run.theta)
    state = np.zeros(size)
    state[0], state[1:1 + n] = run.drives[0], slope * run.drives[0] / n
    predicted[0] = state[1:1 + n].sum() + intercept
    for i in range(1, len(run.times)):
        h = round(float(run.times[i] - run.times[i - 1]), 4)
        if h not in steps:
            phi = scipy.linalg.expm(augmented * h)
            steps[h] = (phi[:size, :size], phi[:size, size])
        transition, gain = steps[h]
        state = transition @ state + gain * run.drives[i - 1]
        predicted[i] = state[1:1 + n].sum() + intercept
    return predicted


def fit_steps(rows: Rows, slope: float, intercept: float, chain: Chain, settle_s: float,
              regulator_lag_s: float | None) -> StepFit:
    """Fit the damping D0 (and the regulator lag when not given) to the steps.

    ``chain`` gives the joints, the geometry and k; its damping is not used.
    """
    run, steps = _trajectory(rows, settle_s)
    fixed_lag = None if regulator_lag_s is None else max(regulator_lag_s, 1e-6)

    def residuals(logs: np.ndarray) -> np.ndarray:
        tau_r = math.exp(logs[1]) if fixed_lag is None else fixed_lag
        predicted = _response(run, slope, intercept, chain, math.exp(logs[0]), tau_r)
        difference: np.ndarray = run.theta - predicted
        return difference

    # Starting guesses: D0 of a few ms times k, tens of ms for the regulators.
    guess = [math.log(0.005 * chain.stiffness)] + ([math.log(0.03)] if fixed_lag is None else [])
    lower = [math.log(1e-5 * chain.stiffness)] + ([math.log(1e-4)] if fixed_lag is None else [])
    upper = [math.log(1.0 * chain.stiffness)] + ([0.0] if fixed_lag is None else [])
    solution = scipy.optimize.least_squares(residuals, guess, bounds=(lower, upper))
    damping = math.exp(solution.x[0])
    tau_r = math.exp(solution.x[1]) if fixed_lag is None else fixed_lag
    rms = math.sqrt(float(np.mean(solution.fun**2)))
    # The noise's share of the error: the fit's standard error (residuals taken as white).
    dof = max(len(solution.fun) - len(solution.x), 1)
    scatter = float(solution.fun @ solution.fun) / dof
    covariance = np.linalg.pinv(solution.jac.T @ solution.jac) * scatter
    relative_error = math.sqrt(max(float(covariance[0, 0]), 0.0))  # of log D0
    return StepFit(damping / chain.stiffness, tau_r, regulator_lag_s is None, steps, rms,
                   damping * relative_error)
