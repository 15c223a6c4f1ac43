"""Many PID variants of one model size integrated in one compiled call, each with its own steps.

The method is the L-stable four-stage Rosenbrock method ROS4 (order 4, embedded order 3;
Hairer and Wanner, Solving ODEs II, Table 7.2, Shampine's coefficients) with the Jacobian's q
columns by forward differences and its p and x columns written out, the stage systems
reduced to one n x n solve. Each variant keeps its own step size and error control, so a
variant that needs small steps costs only its own time. Samples come from a cubic through the
last accepted points. The disturbance switches on at its onset: steps end there and never
straddle it. The steps are compiled (``_ros4``); this module turns scenarios into its arrays
and its arrays into trajectories.

(In numpy the steps ran vectorised over the variants, (B, 3, 3) arrays, about 10 ms of CPU a
variant in call overhead; compiled, a variant takes about a millisecond.)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from labd.model import Chain, Disturbance
from labd.scenarios import Scenario, Trajectory
from labd.sweep import _ros4 as ros4

Array = npt.NDArray[np.float64]

#: Joint angles beyond this [rad] (16 turns) mean the closed loop has run away.
DIVERGENCE_BOUND_RAD = 100.0


def batchable(scenario: Scenario) -> bool:
    """Whether ``integrate_pid_batch`` can run this scenario (continuous PID)."""
    return scenario.controller.kind == "pid" and scenario.control_rate_hz is None


def batch_key(scenario: Scenario) -> tuple[object, ...]:
    """Variants with equal keys share array shapes and equations, so they batch together."""
    return (scenario.plant.n, scenario.disturbance.kind, scenario.duration_s,
            scenario.sample_period_s)


@dataclass
class BatchOutcome:
    """One variant's result: a trajectory, or why it has none."""

    trajectory: Trajectory | None
    diverged_at_s: float | None = None
    steps: int = 0
    rejected: int = 0


_chains: dict[str, Chain] = {}


def plant_chain(scenario: Scenario) -> Chain:
    """``scenario.plant.chain()``, built once per plant: a sweep's variants mostly share one."""
    key = scenario.plant.model_dump_json()
    chain = _chains.get(key)
    if chain is None:
        if len(_chains) >= 256:
            _chains.clear()
        chain = _chains[key] = scenario.plant.chain()
    return chain


def _chunk_arrays(scenarios: list[Scenario]) -> tuple[Array, Array, Array, Array, int]:
    """Each variant's chain and PID as the compiled integrator reads them, stacked."""
    chains = [plant_chain(s) for s in scenarios]
    disturbances = [s.disturbance.disturbance() for s in scenarios]
    par = np.zeros((len(scenarios), ros4.PAR_SIZE))
    for row, (s, chain, d) in enumerate(zip(scenarios, chains, disturbances, strict=True)):
        c = s.controller
        par[row, ros4.P_K], par[row, ros4.P_DAMPING] = chain.stiffness, chain.damping
        par[row, ros4.P_D0] = d.d0
        par[row, ros4.P_ONSET] = d.onset_s if d.kind != "none" else 0.0
        par[row, ros4.P_KP] = float(c.Kp or 0.0)
        par[row, ros4.P_KV] = float(c.Kv or 0.0)
        par[row, ros4.P_KI] = float(c.Ki or 0.0)
        par[row, ros4.P_LOWER], par[row, ros4.P_UPPER] = c.u_min, c.u_max
        par[row, ros4.P_THETA_D] = s.setpoint.theta
    return (np.ascontiguousarray(np.stack([c.coupling for c in chains]), dtype=np.float64),
            np.ascontiguousarray(np.stack([c.lengths for c in chains]), dtype=np.float64),
            np.ascontiguousarray(np.stack([c.gravity_arm for c in chains]), dtype=np.float64),
            par, ros4.KINDS[disturbances[0].kind])


def integrate_pid_batch(
    scenarios: list[Scenario], *, rtol: float = 1e-5, atol: float = 1e-8,
    max_step_s: float = 0.2,
) -> list[BatchOutcome]:
    """Simulate PID scenarios that share ``batch_key``, from rest, each with its own steps.

    Returns one outcome per scenario, in order; a variant whose state leaves
    ``DIVERGENCE_BOUND_RAD`` or stops being finite is stopped there (``diverged_at_s``).
    """
    if not scenarios:
        return []
    keys = {batch_key(s) for s in scenarios}
    if len(keys) != 1 or not all(batchable(s) for s in scenarios):
        raise ValueError("a batch needs continuous-PID scenarios with one batch_key")
    started = time.perf_counter()
    coupling, lengths, arm, par, kind = _chunk_arrays(scenarios)
    B, n = len(scenarios), scenarios[0].plant.n
    duration, period = scenarios[0].duration_s, scenarios[0].sample_period_s
    grids, sizes = _sample_grids(duration, period,
                                 [s.disturbance.disturbance() for s in scenarios])
    samples = np.full((B, grids.shape[1], 2 * n + 1), np.nan)
    outputs = np.full((B, grids.shape[1], ros4.OUTPUTS_SIZE), np.nan)
    counts = np.zeros((B, ros4.COUNTS_SIZE), dtype=np.int64)
    diverged_at = np.full(B, np.nan)
    ros4.integrate_variants(coupling, lengths, arm, par, kind, grids, sizes, float(duration),
                            float(rtol), float(atol), float(max_step_s), 1e-4,
                            DIVERGENCE_BOUND_RAD, samples, outputs, counts, diverged_at)
    wall_s = (time.perf_counter() - started) / B
    outcomes: list[BatchOutcome] = []
    for b in range(B):
        steps, rejected = int(counts[b, ros4.C_STEPS]), int(counts[b, ros4.C_REJECTED])
        if not math.isnan(diverged_at[b]):
            outcomes.append(BatchOutcome(None, float(diverged_at[b]), steps, rejected))
            continue
        keep = slice(0, int(sizes[b]))
        q = samples[b, keep, :n]
        theta = q.sum(axis=1)
        theta_dot = outputs[b, keep, ros4.O_THETA_DOT]
        integral = par[b, ros4.P_KI] * samples[b, keep, 2 * n]
        outcomes.append(BatchOutcome(Trajectory(
            t=grids[b, keep].copy(), theta=theta, theta_dot=theta_dot,
            u=outputs[b, keep, ros4.O_U], estimate=integral, q=q,
            terms={"proportional": par[b, ros4.P_KP] * (par[b, ros4.P_THETA_D] - theta),
                   "derivative": -par[b, ros4.P_KV] * theta_dot, "integral": integral},
            solver_wall_s=wall_s, rhs_evaluations=int(counts[b, ros4.C_EVALUATIONS]),
        ), None, steps, rejected))
    return outcomes


def _sample_grids(duration: float, period: float, disturbances: list[Disturbance]
                  ) -> tuple[Array, npt.NDArray[np.int64]]:
    """Each variant's sample times (rows padded with inf) and how many it has.

    As the scenario runner's: the period's grid, plus a mid-run onset between two samples.
    """
    count = round(duration / period)
    base = np.arange(count + 1) * period
    times = []
    for d in disturbances:
        extra = (d.kind != "none" and 0.0 < d.onset_s < duration
                 and not np.isclose(base, d.onset_s, rtol=1e-9, atol=0.0).any())
        times.append(np.sort(np.append(base, d.onset_s)) if extra else base)
    sizes = np.array([t.size for t in times], dtype=np.int64)
    grids = np.full((len(times), int(sizes.max())), np.inf)
    for row, t in enumerate(times):
        grids[row, : t.size] = t
    return grids, sizes
