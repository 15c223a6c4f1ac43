"""Parameter sweeps over scenario files: local processes by default, Dask when given one."""

from labd.sweep._batched import (
    DIVERGENCE_BOUND_RAD,
    BatchOutcome,
    batch_key,
    batchable,
    integrate_pid_batch,
)
from labd.sweep._map import write_map
from labd.sweep._ros4 import warm
from labd.sweep._runner import (
    FINISHED,
    Progress,
    ResultStore,
    SweepReport,
    plan_chunks,
    run_sweep,
)
from labd.sweep._spec import MAX_VARIANTS, SweepSpec, SweptKey, Variant, apply_overrides, parse_set
from labd.sweep._work import Engine, paper_verdict, run_chunk

__all__ = [
    "DIVERGENCE_BOUND_RAD",
    "FINISHED",
    "MAX_VARIANTS",
    "BatchOutcome",
    "Engine",
    "Progress",
    "ResultStore",
    "SweepReport",
    "SweepSpec",
    "SweptKey",
    "Variant",
    "apply_overrides",
    "batch_key",
    "batchable",
    "integrate_pid_batch",
    "paper_verdict",
    "parse_set",
    "plan_chunks",
    "run_chunk",
    "run_sweep",
    "warm",
    "write_map",
]
