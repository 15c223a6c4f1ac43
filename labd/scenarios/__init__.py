"""Scenarios: closed-loop simulations of the paper's experiments, their files and reports."""

from labd.scenarios._closed_loop import SolverName, Trajectory, simulate

__all__ = ["SolverName", "Trajectory", "simulate"]
