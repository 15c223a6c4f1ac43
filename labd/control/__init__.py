"""Control laws (10)+(26), (29) and the baseline PID, and the paper's stability conditions."""

from labd.control._base import Controller, ControlOutput, OutputLimits
from labd.control._compact import ESTIMATE_STARTS, CompactController, EstimateStart
from labd.control._energy_shaping import (
    EnergyShapingController,
    EstimatorKind,
    ShapingKind,
    shaping_term,
)
from labd.control._estimators import StructuredEstimator, UnstructuredEstimator
from labd.control._linear import LoopAnalysis, analyse_loop, law_jacobians
from labd.control._pid import PIDController
from labd.control._stability import (
    N_MM_PER_N_M,
    PaperGains,
    StabilityCheck,
    check_stability,
    corollary_1_window,
    proposition_2_bound,
    proposition_3_bound,
)

__all__ = [
    "ESTIMATE_STARTS",
    "N_MM_PER_N_M",
    "CompactController",
    "ControlOutput",
    "Controller",
    "EnergyShapingController",
    "EstimateStart",
    "EstimatorKind",
    "LoopAnalysis",
    "OutputLimits",
    "PIDController",
    "PaperGains",
    "ShapingKind",
    "StabilityCheck",
    "StructuredEstimator",
    "UnstructuredEstimator",
    "analyse_loop",
    "check_stability",
    "corollary_1_window",
    "law_jacobians",
    "proposition_2_bound",
    "proposition_3_bound",
    "shaping_term",
]
