"""labd: lab-control daemon for pneumatic soft continuum manipulators.

Implements Franco and Garriga-Casanovas, "Energy-shaping control of soft continuum
manipulators with in-plane disturbances", IJRR 40(1), 2021.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
