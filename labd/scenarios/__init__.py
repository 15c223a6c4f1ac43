"""Scenarios: closed-loop simulations of the paper's experiments, their files and reports."""

from labd.scenarios._closed_loop import SolverName, Trajectory, simulate
from labd.scenarios._files import (
    MAX_SAMPLES,
    ControllerSection,
    PaperClaim,
    Scenario,
    load_scenario,
    validate_scenario,
)
from labd.scenarios._metrics import curvature_deviation, overshoot_pct, settling_time_s, summarise
from labd.scenarios._reproduce import (
    ReproductionRow,
    format_table,
    paper_scenarios_dir,
    reproduce,
)
from labd.scenarios._run import ScenarioResult, run_scenario, write_outputs

__all__ = [
    "MAX_SAMPLES",
    "ControllerSection",
    "PaperClaim",
    "ReproductionRow",
    "Scenario",
    "ScenarioResult",
    "SolverName",
    "Trajectory",
    "curvature_deviation",
    "format_table",
    "load_scenario",
    "overshoot_pct",
    "paper_scenarios_dir",
    "reproduce",
    "run_scenario",
    "settling_time_s",
    "simulate",
    "summarise",
    "validate_scenario",
    "write_outputs",
]
