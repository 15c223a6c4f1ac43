"""The paper's experiments (Section 4.2) on a simulated bench, through the daemon's own loop."""

from labd.experiments._files import (
    EXPERIMENT_QUANTITIES,
    Experiment,
    ExperimentClaim,
    load_experiment,
)
from labd.experiments._reproduce import (
    ExperimentRow,
    experiments_dir,
    format_experiment_table,
    reproduce_experiments,
    write_outputs,
)
from labd.experiments._run import ExperimentResult, StepTrace, VirtualClock, run_experiment

__all__ = [
    "EXPERIMENT_QUANTITIES",
    "Experiment",
    "ExperimentClaim",
    "ExperimentResult",
    "ExperimentRow",
    "StepTrace",
    "VirtualClock",
    "experiments_dir",
    "format_experiment_table",
    "load_experiment",
    "reproduce_experiments",
    "run_experiment",
    "write_outputs",
]
