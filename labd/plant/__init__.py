"""The simulated manipulator: dynamics (2), a stiff integrator, zero-order-hold stepping."""

from labd.plant import _kernel as kernel
from labd.plant._dynamics import Derivative, StateRate, StiffRate, derivative, ros2_step
from labd.plant._plant import INTEGRATORS, IntegratorName, LaggedStep, Plant, chain_arrays

__all__ = [
    "INTEGRATORS",
    "Derivative",
    "IntegratorName",
    "LaggedStep",
    "Plant",
    "StateRate",
    "StiffRate",
    "chain_arrays",
    "derivative",
    "kernel",
    "ros2_step",
]
