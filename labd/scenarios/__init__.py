"""Scenarios: closed-loop simulations of the paper's experiments, their files and reports."""

from labd.scenarios._closed_loop import SolverName, Trajectory, simulate
from labd.scenarios._files import (
    MAX_SAMPLES,
    ControllerSection,
    PaperClaim,
    Scenario,
    StrictTable,
    file_error,
    load_scenario,
    read_toml,
    validate_scenario,
    within_claim,
)
from labd.scenarios._metrics import curvature_deviation, overshoot_pct, settling_time_s, summarise
from labd.scenarios._reproduce import (
    ReproductionRow,
    format_table,
    paper_scenarios_dir,
    plain_table,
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
    "StrictTable",
    "Trajectory",
    "curvature_deviation",
    "file_error",
    "format_table",
    "load_scenario",
    "overshoot_pct",
    "paper_scenarios_dir",
    "plain_table",
    "read_toml",
    "reproduce",
    "run_scenario",
    "settling_time_s",
    "simulate",
    "summarise",
    "validate_scenario",
    "within_claim",
    "write_outputs",
]
