"""Rigs: the device set a hardware profile names (simulated, emulated or real)."""

from labd.rig._base import VENTED, Actuation, Rig, RigSample, as_triple
from labd.rig._build import build_rig
from labd.rig._progress import announce_if_slow
from labd.rig._sim import SimRig

__all__ = ["VENTED", "Actuation", "Rig", "RigSample", "SimRig", "announce_if_slow", "as_triple",
           "build_rig"]
