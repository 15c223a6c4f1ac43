"""``labd reproduce``: one scenario per panel of the paper's simulation figures, and a table."""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labd.core import ScenarioError, shipped_data_dir
from labd.scenarios._files import load_scenario
from labd.scenarios._run import ScenarioResult, run_scenario, write_outputs


def paper_scenarios_dir() -> Path:
    """The scenario files that ship with labd (``scenarios/paper``, in a wheel too)."""
    return shipped_data_dir("scenarios/paper")


@dataclass(frozen=True)
class ReproductionRow:
    """One line of the table: a quantity, what the paper says, what labd got."""

    scenario: str
    figure: str
    quantity: str
    paper: str
    labd: float
    agrees: bool
    #: The run left the physical range: none of its claims can hold.
    diverged: bool = False
    #: The solver gave up on a state still in range: none of its claims was computed.
    solver_failed: bool = False
    note: str = ""


def _run_file(path: Path) -> ScenarioResult:
    return run_scenario(load_scenario(path))


def _max_difference(a: ScenarioResult, b: ScenarioResult) -> float:
    return float(np.max(np.abs(a.trajectory.theta - np.interp(
        a.trajectory.t, b.trajectory.t, b.trajectory.theta))))


def reproduce(
    scenario_dir: Path | None = None,
    out_dir: Path | None = None,
    workers: int = 2,
    progress: Callable[[str], None] | None = None,
) -> list[ReproductionRow]:
    """Run every scenario in ``scenario_dir`` and check each of its ``[[paper]]`` claims."""
    directory = scenario_dir if scenario_dir is not None else paper_scenarios_dir()
    paths = sorted(directory.glob("*.toml"))
    if not paths:
        raise FileNotFoundError(f"no scenario files in {directory}")
    for path in paths:
        load_scenario(path)  # every file valid before anything runs
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        results = dict(zip((p.stem for p in paths), pool.map(_run_file, paths), strict=True))
    rows: list[ReproductionRow] = []
    for name, result in results.items():
        if progress is not None:
            progress(name)
        if out_dir is not None:
            write_outputs(result, out_dir / name)
        for claim in result.scenario.paper:
            if claim.quantity == "max_theta_difference_rad":
                if claim.reference is None or claim.reference not in results:
                    raise ScenarioError(directory / f"{name}.toml", "paper.reference",
                                        f"{claim.reference!r} is not a scenario in {directory}")
                value = _max_difference(result, results[claim.reference])
            else:
                raw = result.summary.get(claim.quantity)
                if not isinstance(raw, int | float):
                    raw = math.nan
                value = float(raw)
            status = result.summary["status"]
            note = ""
            if status == "diverged":
                note = (f"at t = {result.summary['diverged_at_s']:.4g} s: "
                        f"{result.summary['diverged_reason']}")
            elif status == "solver_failed":
                note = (f"at t = {result.summary['solver_failed_at_s']:.4g} s: "
                        f"{result.summary['solver_failure']}")
            rows.append(ReproductionRow(
                scenario=name, figure=result.scenario.figure, quantity=claim.quantity,
                paper=claim.says, labd=value, agrees=claim.holds(value) and status == "ok",
                diverged=status == "diverged", solver_failed=status == "solver_failed",
                note=note,
            ))
    return rows


def format_table(rows: list[ReproductionRow]) -> str:
    """A plain-text table: figure, scenario, quantity, paper, labd, agreement."""
    header = ("figure", "scenario", "quantity", "paper", "labd", "ok")
    return plain_table(header, [(r.figure, r.scenario, r.quantity, r.paper, f"{r.labd:.4g}",
                                 "yes" if r.agrees else "NO") for r in rows])


def plain_table(header: tuple[str, ...], body: list[tuple[str, ...]]) -> str:
    """Columns padded to their widest cell, a rule under the header."""
    widths = [max(len(str(x)) for x in column) for column in zip(header, *body, strict=True)]
    lines = ["  ".join(str(x).ljust(w) for x, w in zip(line, widths, strict=True)).rstrip()
             for line in (header, *body)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
