"""The default solver against a tight Radau reference, on scenarios drawn across every option.

Laws, input limits (including the PID's anti-windup switching), disturbances and their onsets,
both plants and n = 1..8: the default (compiled Rodas3) must stay within 1e-4 rad RMS of
scipy's Radau at rtol 1e-9 on the Python laws, and finish whenever the reference does.

A PID's anti-windup switch (the integral frozen or not; sliding along an input limit when the
field on each side points into the surface) is handled in modes by the default solver and by
labd's Radau alike, so neither is the other's independent check there. A PID's reference is
the limit of smoothed switches: the same loop with the freeze spread over a band of ``v`` that
shrinks, written here from ``labd.model`` and integrated by scipy's Radau
(``smoothed_switch_pid``); it converges to the discontinuous loop's solution, whatever the
solvers under test do at the switch. Both must agree with it.
"""

import math
import os

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from labd.control import CompactController, EnergyShapingController, OutputLimits, PIDController
from labd.core import Reference
from labd.model import Chain, Disturbance, mass_matrix, velocity_quadratic
from labd.scenarios import simulate

#: (length, mass, stiffness, damping): Section 4.1's ideal manipulator, the Section 4.2 prototype.
PLANTS = {"ideal": (0.1, 1.5, 5.0, 0.01), "prototype": (0.03, 0.0015, 0.004, 3e-5)}
DURATION_S = 0.4


def pid_case(plant, n, disturbance, gains, limits, theta_d):
    """A PID scenario of the strategies' kind, written out (``gains`` = Kp, Kv, Ki)."""
    length, mass, stiffness, damping = PLANTS[plant]
    chain = Chain.paper(n, length=length, mass=mass, stiffness=stiffness, damping=damping)
    Kp, Kv, Ki = gains
    pid = PIDController(Kp=Kp, Kv=Kv, Ki=Ki, limits=OutputLimits(*limits))
    return chain, disturbance, pid, Reference(theta_d=theta_d)


@st.composite
def scenarios(draw):
    plant = draw(st.sampled_from(sorted(PLANTS)))
    length, mass, stiffness, damping = PLANTS[plant]
    n = draw(st.integers(1, 8))
    chain = Chain.paper(n, length=length, mass=mass, stiffness=stiffness, damping=damping)
    scale = stiffness / 5.0  # gains in proportion to the plant's stiffness
    kind = draw(st.sampled_from(["none", "tip_moment", "tip_force", "gravity"]))
    value = {"none": 0.0, "tip_moment": draw(st.floats(-1, 1)) * scale,
             "tip_force": draw(st.floats(-10, 10)) * scale,
             "gravity": draw(st.floats(0, 100)) * (1.0 if plant == "ideal" else 0.05)}[kind]
    onset = draw(st.sampled_from([0.0, 0.05, 0.123, 0.2]))
    disturbance = Disturbance(kind, value, onset_s=onset,
                              mounting=draw(st.sampled_from(["up", "down"])))
    lower, upper = draw(st.sampled_from(
        [(-math.inf, math.inf), (0.0, math.inf), (0.0, 0.6), (-0.2, 0.4)]))
    limits = OutputLimits(lower * scale, upper * scale)
    law = draw(st.sampled_from(["pid", "compact", "energy_shaping"]))
    if law == "pid":
        controller = PIDController(Kp=draw(st.floats(0.05, 1)) * scale,
                                   Kv=draw(st.floats(0.01, 0.3)) * scale,
                                   Ki=draw(st.floats(0, 20)) * scale, limits=limits)
    else:
        gains = {"kv": draw(st.floats(0.5, 5)), "kp": draw(st.floats(0, 0.05)),
                 "km": draw(st.floats(5, 25)),
                 "alpha": draw(st.floats(0, 25)), "gamma": draw(st.floats(0, 0.05))}
        if plant == "prototype":  # the daemon's gains for the prototype are far smaller
            gains.update(kv=gains["kv"] * 1e-4, km=gains["km"] * 1e-2)
        if law == "compact":
            controller = CompactController(k=stiffness, D0=damping, n=draw(st.integers(1, 30)),
                                           limits=limits, **gains)
        else:
            structured = kind != "none" and draw(st.booleans())
            controller = EnergyShapingController(
                chain, estimator="structured" if structured else "unstructured",
                direction=disturbance, limits=limits,
                shaping=draw(st.sampled_from(["standard", "linear", "nonlinear"])), **gains)
    reference = Reference(theta_d=draw(st.floats(0.05, 1.5)) * draw(st.sampled_from([-1, 1])))
    return chain, disturbance, controller, reference


#: Examples per suite run, the same ones every time (a scenario that slides along an input
#: limit can take the default solver seconds); a wider, random search by hand:
#: LABD_SOLVER_EXAMPLES=300 pytest tests/scenarios/test_solver_property.py
EXAMPLES = int(os.environ.get("LABD_SOLVER_EXAMPLES", "0"))


@settings(max_examples=EXAMPLES or 12, derandomize=not EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
@example(pid_case("prototype", 7, Disturbance("tip_force", -0.0012207000671538653, onset_s=0.0),
                  (6.388951674285407e-05, 0.00012745014494332436, 0.004), (-0.00016, 0.00032),
                  0.8242494910427214))  # drawn: 2.1e-4 rad off while a switch restarted long
def test_the_default_solver_agrees_with_a_tight_radau_reference(case) -> None:
    chain, disturbance, controller, reference = case
    fast = simulate(chain, disturbance, controller, reference, DURATION_S)
    tight = simulate(chain, disturbance, controller, reference, DURATION_S,
                     solver="radau", rtol=1e-9, atol=1e-12)
    reference_theta = tight.theta if tight.status == "ok" else None
    if isinstance(controller, PIDController):
        # labd's Radau runs the PID in the same modes as the default (written apart, but to
        # the same rules): the reference is the smoothed switches' limit, which shares
        # nothing with either, and labd's Radau is checked against it too.
        width = 1e-6 * chain.stiffness / 5.0
        smoothed = smoothed_switch_pid(chain, disturbance, controller, reference, fast.t, width)
        if smoothed is not None and tight.status == "ok":
            assert float(np.sqrt(np.mean((tight.theta - smoothed) ** 2))) <= 1e-4
        reference_theta = smoothed if smoothed is not None else reference_theta
    if reference_theta is not None:
        assert fast.status == "ok", fast.diverged_reason
        assert fast.t.size == reference_theta.size
        assert tight.status != "ok" or np.array_equal(fast.t, tight.t)
        rms = float(np.sqrt(np.mean((fast.theta - reference_theta) ** 2)))
        if os.environ.get("LABD_SOLVER_REPORT"):
            with open(os.environ["LABD_SOLVER_REPORT"], "a") as report:
                report.write(f"{controller.kind} n={chain.n} {disturbance.kind} "
                             f"limits={controller.limits} rms={rms:.3g} "
                             f"evals={fast.rhs_evaluations}\n")
        assert rms <= 1e-4
        assert np.all(np.isfinite(fast.theta)) and np.all(np.isfinite(fast.u))


def smoothed_switch_pid(chain, disturbance, pid, reference, grid, width):
    """theta at ``grid`` of the PID loop with its anti-windup switch smoothed over ``width``.

    Written from labd.model's M(q) and dH/dq and the PID's equations, not the kernel's: the
    integral runs at ``e`` times ``(1 - tanh((v - limit) / width)) / 2`` near the limit the
    error pushes towards (1 inside, 0 well past it) instead of switching off at ``v = limit``.
    Radau at rtol 1e-10 on each side of the onset.
    """
    n = chain.n
    lower, upper = pid.limits.lower, pid.limits.upper
    theta_d = reference.theta_d

    def rates(t, y, on):
        q, p, z = y[:n], y[n : 2 * n], y[2 * n]
        qdot = np.linalg.solve(mass_matrix(chain, q), p)
        e = theta_d - q.sum()
        v = pid.Kp * e - pid.Kv * qdot.sum() + pid.Ki * z
        if e > 0 and upper < math.inf:
            running = 0.5 * (1.0 - math.tanh((v - upper) / width))
        elif e < 0 and lower > -math.inf:
            running = 0.5 * (1.0 + math.tanh((v - lower) / width))
        else:
            running = 1.0
        pushed = disturbance.d0 * disturbance.direction(chain, q) if on else 0.0
        pdot = (velocity_quadratic(chain, q, qdot) - chain.stiffness * q
                - chain.damping * qdot + min(max(v, lower), upper) - pushed)
        return np.concatenate([qdot, pdot, [running * e]])

    inertia = float(np.mean(np.diag(mass_matrix(chain, np.zeros(n)))))
    atol = np.concatenate([np.full(n, 1e-12), np.full(n, 1e-12 * inertia), [1e-12]])
    grid = np.asarray(grid)
    onset = disturbance.onset_s if disturbance.kind != "none" else math.inf
    pieces = [(grid[0], min(onset, grid[-1]), False)]
    if onset < grid[-1]:
        pieces.append((max(onset, grid[0]), grid[-1], True))
    y = np.zeros(2 * n + 1)
    theta = np.full(grid.size, np.nan)
    for start, end, on in pieces:
        inside = (grid >= start) & (grid <= end)
        if end > start:
            with np.errstate(all="ignore"):  # a trial step far off is Radau's to reject
                solution = solve_ivp(lambda t, yy, on=on: rates(t, yy, on), (start, end), y,
                                     method="Radau", rtol=1e-10, atol=atol,
                                     t_eval=grid[inside])
            if not (solution.success and np.all(np.isfinite(solution.y))):
                return None
            theta[inside] = solution.y[:n].sum(axis=0)
            y = solution.y[:, -1]
        else:
            theta[inside] = y[:n].sum()
    return theta


def slid(trajectory, limits) -> bool:
    """Whether the integral moved between two samples with u held at a limit (sliding)."""
    u, integral = trajectory.u, trajectory.terms["integral"]
    pinned = (u == limits.lower) | (u == limits.upper)
    moved = np.abs(np.diff(integral)) > 1e-9 * np.maximum(1.0, np.abs(integral[1:]))
    return bool(np.any(pinned[1:] & pinned[:-1] & moved))


def readme_sliding_case():
    """The README's case: Rodas3 used to stall on it at t = 0.03 s (200 000 steps)."""
    chain = Chain.paper(2, length=0.1, mass=1.5, stiffness=5.0, damping=0.01)
    pid = PIDController(Kp=0.83, Kv=0.025, Ki=19.34, limits=OutputLimits(0.0, 0.6))
    return chain, Disturbance("tip_moment", -0.198, onset_s=0.05), pid, Reference(theta_d=1.05)


def test_a_pid_sliding_along_its_limit_finishes_on_the_smoothed_switches_limit() -> None:
    chain, disturbance, pid, reference = readme_sliding_case()
    fast = simulate(chain, disturbance, pid, reference, DURATION_S)
    assert fast.status == "ok", fast.diverged_reason
    assert fast.rhs_evaluations < 30_000  # it stalled after 1.07 million
    assert slid(fast, pid.limits)
    assert np.all(fast.u == 0.6)  # u held at the limit throughout; the integral still moves
    distances = []
    for width in (1e-4, 1e-6):  # N m of v
        smoothed = smoothed_switch_pid(chain, disturbance, pid, reference, fast.t, width)
        assert smoothed is not None
        distances.append(float(np.sqrt(np.mean((fast.theta - smoothed) ** 2))))
    # The smoothed loops close in on the default solver's answer as the band narrows.
    assert distances[1] < 2e-6
    assert distances[1] < distances[0] / 4


@st.composite
def sliding_scenarios(draw):
    """A PID pressed against an input limit: drawn so that it often slides along it."""
    plant = draw(st.sampled_from(sorted(PLANTS)))
    length, mass, stiffness, damping = PLANTS[plant]
    n = draw(st.integers(1, 8))
    chain = Chain.paper(n, length=length, mass=mass, stiffness=stiffness, damping=damping)
    scale = stiffness / 5.0
    kind = draw(st.sampled_from(["none", "tip_moment", "tip_force", "gravity"]))
    value = {"none": 0.0, "tip_moment": draw(st.floats(-1, 1)) * scale,
             "tip_force": draw(st.floats(-10, 10)) * scale,
             "gravity": draw(st.floats(0, 100)) * (1.0 if plant == "ideal" else 0.05)}[kind]
    disturbance = Disturbance(kind, value, onset_s=draw(st.sampled_from([0.0, 0.05, 0.123])),
                              mounting=draw(st.sampled_from(["up", "down"])))
    lower, upper = draw(st.sampled_from([(0.0, 0.6), (-0.2, 0.4), (0.0, math.inf)]))
    pid = PIDController(Kp=draw(st.floats(0.05, 1)) * scale, Kv=draw(st.floats(0.01, 0.3)) * scale,
                        Ki=draw(st.floats(5, 20)) * scale,
                        limits=OutputLimits(lower * scale, upper * scale))
    reference = Reference(theta_d=draw(st.floats(0.5, 1.5)) * draw(st.sampled_from([-1, 1])))
    return chain, disturbance, pid, reference


SLIDING_EXAMPLES = int(os.environ.get("LABD_SLIDING_EXAMPLES", "0"))


@settings(max_examples=SLIDING_EXAMPLES or 3, derandomize=not SLIDING_EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(sliding_scenarios())
@example(pid_case("ideal", 2, Disturbance("gravity", 71.41472561752788, onset_s=0.05,
                                          mounting="down"),
                  (0.6838072945545899, 0.044529115142814636, 16.79008850295809), (-0.2, 0.4),
                  -0.7073828798310331))  # drawn; slides
@example(pid_case("ideal", 4, Disturbance("tip_moment", -0.7610130281977927, onset_s=0.123),
                  (0.6737607927784504, 0.01, 17.80081941304563), (0.0, 0.6),
                  1.4161174685590794))  # drawn; slides
def test_the_default_solver_agrees_with_the_smoothed_switch_limit_on_sliding_pids(case) -> None:
    chain, disturbance, pid, reference = case
    fast = simulate(chain, disturbance, pid, reference, DURATION_S)
    width = 1e-6 * chain.stiffness / 5.0  # N m of v, in proportion to the plant's inputs
    smoothed = smoothed_switch_pid(chain, disturbance, pid, reference, fast.t, width)
    if smoothed is None:  # no reference to compare with
        return
    assert fast.status == "ok", fast.diverged_reason
    rms = float(np.sqrt(np.mean((fast.theta - smoothed) ** 2)))
    if os.environ.get("LABD_SOLVER_REPORT"):
        with open(os.environ["LABD_SOLVER_REPORT"], "a") as report:
            report.write(f"sliding={slid(fast, pid.limits)} n={chain.n} {disturbance!r} "
                         f"k={chain.stiffness} {pid.gains()} limits={pid.limits} "
                         f"theta_d={reference.theta_d} rms={rms:.3g} "
                         f"evals={fast.rhs_evaluations}\n")
    assert rms <= 1e-4
