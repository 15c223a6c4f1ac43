"""``labd reproduce --experiments``: the paper's Section 4.2 experiments, and a table."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from labd.core import ScenarioError, shipped_data_dir
from labd.experiments._files import Experiment, ExperimentClaim, load_experiment
from labd.experiments._plots import plot_panel
from labd.experiments._run import (
    ExperimentResult,
    experiment_profile,
    max_theta_difference,
    run_experiment,
    trace_rows,
)
from labd.scenarios import plain_table


def experiments_dir() -> Path:
    """The experiment files that ship with labd (``scenarios/experiments``, in a wheel too)."""
    return shipped_data_dir("scenarios/experiments")


@dataclass(frozen=True)
class ExperimentRow:
    """One line of the table: a quantity, what the paper says, what labd got."""

    experiment: str
    figure: str
    quantity: str
    paper: str
    labd: float
    agrees: bool
    #: The claim is one labd's bench is known to disagree with (the reason), else "".
    known: str = ""

    @property
    def ok(self) -> bool:
        """A known disagreement is fine while it disagrees; any other row must agree."""
        return not self.agrees if self.known else self.agrees

    @property
    def verdict(self) -> str:
        """``yes``, ``NO``, ``known`` (a documented disagreement) or ``STALE`` (it now agrees)."""
        if self.known:
            return "STALE" if self.agrees else "known"
        return "yes" if self.agrees else "NO"


def _run_file(path: Path) -> ExperimentResult:
    return run_experiment(load_experiment(path), path.stem)


def _value(claim: ExperimentClaim, result: ExperimentResult,
           results: dict[str, ExperimentResult], source: Path) -> float:
    if claim.reference is not None and claim.reference not in results:
        raise ScenarioError(source, "paper.reference",
                            f"{claim.reference!r} is not an experiment in {source.parent}")
    if claim.quantity == "max_theta_difference_rad":
        assert claim.reference is not None
        return max_theta_difference(result, results[claim.reference])
    value = result.summary.get(claim.quantity, math.nan)
    if claim.reference is None:
        return value
    other = results[claim.reference].summary.get(claim.quantity, math.nan)
    if claim.compare == "difference":
        return value - other
    return value / other if other else math.nan


def reproduce_experiments(
    directory: Path | None = None,
    out_dir: Path | None = None,
    workers: int = 2,
    only: list[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[ExperimentRow]:
    """Run the experiments in ``directory`` (``only``: these names and their references)."""
    folder = directory if directory is not None else experiments_dir()
    paths = {p.stem: p for p in sorted(folder.glob("*.toml"))}
    if not paths:
        raise FileNotFoundError(f"no experiment files in {folder}")
    experiments: dict[str, Experiment] = {name: load_experiment(p) for name, p in paths.items()}
    chosen = set(paths) if only is None else set(only)
    unknown = sorted(chosen - set(paths))
    if unknown:
        raise FileNotFoundError(f"no experiment {unknown[0]!r} in {folder}")
    for name in sorted(chosen):  # a claim's reference runs too
        chosen |= {c.reference for c in experiments[name].paper if c.reference is not None
                   and c.reference in paths}
    names = sorted(chosen)
    for name in names:  # a bad profile or envelope is named before anything runs
        experiment_profile(experiments[name], str(paths[name]))
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        results = dict(zip(names, pool.map(_run_file, [paths[n] for n in names]), strict=True))
    rows: list[ExperimentRow] = []
    for name in names if only is None else [n for n in names if n in set(only)]:
        result = results[name]
        if progress is not None:
            progress(name)
        for claim in result.experiment.paper:
            value = _value(claim, result, results, paths[name])
            faulted = result.summary.get("faults", 0.0) > 0 and claim.quantity != "faults"
            quantity = claim.quantity
            if claim.reference is not None and claim.quantity != "max_theta_difference_rad":
                quantity += f" {'/' if claim.compare == 'ratio' else '-'} {claim.reference}"
            elif claim.reference is not None:
                quantity += f" vs {claim.reference}"
            rows.append(ExperimentRow(
                experiment=name, figure=result.experiment.figure, quantity=quantity,
                paper=claim.says, labd=value, agrees=claim.holds(value) and not faulted,
                known=claim.known_disagreement or ""))
    if out_dir is not None:
        write_outputs(results, out_dir)
    return rows


def write_outputs(results: dict[str, ExperimentResult], out_dir: Path) -> None:
    """Per experiment a CSV of every tick and its summary; per panel a PNG in the paper's layout."""
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = out_dir / "runs"
    runs.mkdir(exist_ok=True)
    panels: dict[str, list[ExperimentResult]] = {}
    for name, result in results.items():
        rows = trace_rows(result)
        with (runs / f"{name}.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        summary = {k: (v if math.isfinite(v) else None) for k, v in result.summary.items()}
        (runs / f"{name}.json").write_text(json.dumps(summary, indent=2) + "\n")
        panels.setdefault(result.experiment.panel_key, []).append(result)
    for key, members in panels.items():
        plot_panel(key, members, out_dir / f"{_slug(key)}.png")


def _slug(text: str) -> str:
    return "".join(c.lower() if c.isalnum() else "_" for c in text).strip("_").replace("__", "_")


def format_experiment_table(rows: list[ExperimentRow]) -> str:
    """A plain-text table: figure, experiment, quantity, paper, labd, ok."""
    header = ("figure", "experiment", "quantity", "paper", "labd", "ok")
    return plain_table(header, [(r.figure, r.experiment, r.quantity, r.paper, f"{r.labd:.4g}",
                                 r.verdict) for r in rows])
