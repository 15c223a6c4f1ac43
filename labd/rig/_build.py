"""Choose the rig a profile's tier names: no ``if simulated`` anywhere else."""

from __future__ import annotations

import logging

from labd.hardware import RegulatorCalibration
from labd.model import Chain, Disturbance
from labd.profiles import Profile
from labd.rig._base import Rig
from labd.rig._progress import announce_if_slow
from labd.rig._sim import SimRig

log = logging.getLogger("labd.rig")


def build_rig(profile: Profile, *, start_s: float = 0.0) -> Rig:
    """The rig for ``profile`` (not started)."""
    plant = profile.plant
    chain = Chain.of_plant(plant)
    regulators = (RegulatorCalibration.from_profile(profile.regulators)
                  if profile.regulators is not None else None)
    if profile.tier == "sim":
        emulator = profile.emulator
        disturbance = None
        if emulator is not None and emulator.disturbance.kind != "none":
            d = emulator.disturbance
            disturbance = Disturbance(d.kind, d.value, d.onset_s, d.mounting)
        def sim_rig() -> SimRig:
            return SimRig(
                chain,
                moment_per_bar_n_m=profile.actuation.moment_per_bar_n_m,
                regulator_lag_s=emulator.regulator_lag_s if emulator else 0.05,
                noise_deg_rms=emulator.tracker_noise_deg_rms if emulator else 0.0,
                bending_plane_rad=emulator.bending_plane_rad if emulator else 0.0,
                disturbance=disturbance,
                seed=emulator.seed if emulator else None,
                start_s=start_s,
                regulators=regulators,
            )

        # Its plant loads the compiled kernel: a compile (the first start after an install)
        # takes about a minute, and says so rather than look like a hang.
        return announce_if_slow(sim_rig, log.warning, "compiling the simulator's kernel",
                                "once after an install, about a minute; `labd warm` does it "
                                "ahead")
    from labd.rig._hardware import HardwareRig

    return HardwareRig(profile, chain, regulators)
