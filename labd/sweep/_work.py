"""What a worker does with a chunk of variants: simulate them and make one row each.

Continuous-PID variants of one model size run together in the batched integrator; every
other variant goes through ``run_scenario`` unchanged. A variant that raises becomes an
``error`` row with its message; the other variants of its chunk are unaffected.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Literal

from labd.control import check_stability
from labd.scenarios import Scenario, run_scenario, summarise
from labd.sweep._batched import batchable, integrate_pid_batch, plant_chain
from labd.sweep._spec import Variant

Engine = Literal["auto", "scenario"]
BATCHED_ENGINE = "batched-ros4"

#: Summary entries that are not one number per variant and stay out of the table.
_NOT_COLUMNS = ("controller", "final_q_rad")


def worker_name() -> str:
    """The Dask worker's address, or ``local``."""
    # A Dask worker has imported distributed already; a local process need not (2 s).
    distributed = sys.modules.get("distributed")
    if distributed is None:
        return "local"
    try:
        return str(distributed.get_worker().address)
    except ValueError:
        return "local"


def paper_verdict(scenario: Scenario) -> tuple[bool | None, str]:
    """Whether the paper's conditions (Props 2, 3, Corollary 1) hold for these gains.

    ``None`` for the PID, for which the paper states none. Uses the controller's own belief
    of k and D0 (that is what the conditions are about); ``check_stability`` takes SI and,
    like the daemon's warnings, evaluates every condition in the paper's units (N mm).
    """
    c, plant = scenario.controller, scenario.plant
    if c.kind == "pid":
        return None, "no condition for the PID"
    D0 = c.D0 if c.D0 is not None else plant.damping
    checks = check_stability(
        c.kind, k=c.k if c.k is not None else plant.stiffness,
        D0=D0,
        n=c.n if c.n is not None else plant.n,
        kv=c.kv or 0.0, kp=c.kp or 0.0, km=c.km or 1.0, alpha=c.alpha or 0.0, gamma=c.gamma,
        mT=plant.mass,
    )
    failed = [check.condition for check in checks if not check.holds]
    return not failed, ("fails " + "; ".join(failed)) if failed else "holds"


def _row(variant: Variant, engine: str, status: str, message: str,
         summary: dict[str, Any] | None, wall_s: float, worker: str) -> dict[str, Any]:
    holds, verdict = paper_verdict(variant.scenario)
    row: dict[str, Any] = {"index": variant.index, **variant.overrides, "status": status,
                           "message": message}
    if summary is not None:
        for key, value in summary.items():
            if key in _NOT_COLUMNS or key == "status":
                continue
            if isinstance(value, bool | int | float) or value is None:
                row[key] = value
    row["paper_conditions"] = verdict
    row["paper_conditions_hold"] = holds
    row["engine"] = engine
    row["wall_s"] = wall_s
    row["worker"] = worker
    return row


def _status_of(summary: dict[str, Any]) -> tuple[str, str]:
    status = summary.get("status")
    if isinstance(status, str) and status != "ok":
        reason = next((summary[key] for key in ("message", "reason", "diverged_reason",
                                                "solver_failure") if summary.get(key)), "")
        return status, str(reason)
    final = summary.get("final_theta_rad")
    if final is None or (isinstance(final, float) and not math.isfinite(final)):
        return "diverged", "the tip rotation is not finite at the end"
    return "ok", ""


def _run_one(variant: Variant, worker: str) -> dict[str, Any]:
    scenario = variant.scenario
    engine = f"scenario-{scenario.solver}"
    started = time.perf_counter()
    try:
        summary = run_scenario(scenario).summary
    except Exception as exc:  # one bad variant must not take its chunk down
        return _row(variant, engine, "error", f"{type(exc).__name__}: {exc}", None,
                    time.perf_counter() - started, worker)
    status, message = _status_of(summary)
    return _row(variant, engine, status, message, summary, time.perf_counter() - started,
                worker)


def _run_batch(variants: list[Variant], worker: str) -> list[dict[str, Any]]:
    started = time.perf_counter()
    try:
        outcomes = integrate_pid_batch([v.scenario for v in variants])
    except Exception as exc:
        wall = (time.perf_counter() - started) / len(variants)
        return [_row(v, BATCHED_ENGINE, "error", f"{type(exc).__name__}: {exc}", None, wall,
                     worker) for v in variants]
    rows = []
    wall = (time.perf_counter() - started) / len(variants)
    for variant, outcome in zip(variants, outcomes, strict=True):
        if outcome.trajectory is None:
            rows.append(_row(variant, BATCHED_ENGINE, "diverged",
                             f"the state ran away at t = {outcome.diverged_at_s:.4g} s",
                             {"diverged_at_s": outcome.diverged_at_s}, wall, worker))
            continue
        scenario = variant.scenario
        summary = summarise(outcome.trajectory, scenario.setpoint.theta,
                            plant_chain(scenario), scenario.disturbance.disturbance())
        summary["steps"] = outcome.steps
        status, message = _status_of(summary)
        rows.append(_row(variant, BATCHED_ENGINE, status, message, summary, wall, worker))
    return rows


def run_chunk(variants: list[Variant], engine: Engine = "auto") -> list[dict[str, Any]]:
    """One row per variant, in order; ``wall_s`` of a batch is each variant's share."""
    worker = worker_name()
    if engine == "auto" and len(variants) > 1 and all(batchable(v.scenario) for v in variants):
        return _run_batch(variants, worker)
    if engine == "auto" and len(variants) == 1 and batchable(variants[0].scenario):
        return _run_batch(variants, worker)
    return [_run_one(v, worker) for v in variants]
