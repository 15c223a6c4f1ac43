"""Experiment files (``scenarios/experiments/*.toml``): the paper's Section 4.2 protocols.

An experiment names a hardware profile, how the manipulator is mounted in gravity, a tip
mass and when it goes on, the law with the paper's gains (in the paper's N mm units), the
steps and their repeats, and the paper's claims with their tolerances. Validated whole
before anything runs; errors name the file and the dotted key (``ScenarioError``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationError, model_validator

from labd.scenarios import StrictTable, file_error, read_toml, within_claim

Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]

#: The paper's gains are in N mm (moments), labd's in N m: these scale by 1e-3.
N_MM_GAINS = frozenset({"kv", "kp", "Kp", "Kv", "Ki"})

#: What a claim may name (per experiment; ``reference`` turns it into a ratio or difference).
EXPERIMENT_QUANTITIES: frozenset[str] = frozenset({
    "overshoot_pct", "final_error_pct", "rise_time_s", "settling_time_s", "late_swing_rad",
    "late_swing_growth", "theta_std_at_1s_rad", "theta_std_at_2s_rad", "dip_rad",
    "input_rise_over_estimate_rise", "max_theta_difference_rad", "faults",
})




class MountingSection(StrictTable):
    """``[mounting]``: gravity relative to the bending plane (the loading picture).

    ``"against_bending"``: horizontal manipulator bending upwards, gravity in the bending
    plane pulling the links and the tip mass back (labd's ``gravity`` disturbance, mounting
    "up"); ``"along_bending"``: bending downwards (mounting "down"); ``"none"``: no weight.
    ``g_m_s2`` is the component of gravity in the bending plane.
    """

    gravity: Literal["against_bending", "along_bending", "none"] = "against_bending"
    g_m_s2: NonNegative = 9.81


class LoadSection(StrictTable):
    """``[load]``: a point mass at the tip and when it is attached."""

    tip_mass_kg: NonNegative = 0.0
    attach: Literal["never", "start", "at_setpoint"] = "never"
    #: ``at_setpoint``: this long after theta (measured) first reaches the setpoint [s].
    delay_s: NonNegative = 0.0
    #: ``at_setpoint``: the mass goes on over this long (a hand lets its weight go), its
    #: inertia and weight growing linearly; 0: at once [s].
    attach_over_s: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)] = 0.0

    @model_validator(mode="after")
    def _mass_if_attached(self) -> LoadSection:
        if self.attach != "never" and self.tip_mass_kg <= 0:
            raise ValueError(f"attach = {self.attach!r} needs tip_mass_kg > 0")
        return self


class ControllerSection(StrictTable):
    """``[controller]``: the law and its gains by the paper's names, in the paper's N mm units."""

    kind: Literal["compact", "pid"]
    kv: NonNegative | None = None
    kp: NonNegative | None = None
    km: Positive | None = None
    alpha: NonNegative | None = None
    n: Annotated[int, Field(ge=1, le=1000)] | None = None
    Kp: NonNegative | None = None
    Kv: NonNegative | None = None
    Ki: NonNegative | None = None
    #: Law (29) only: where xi starts at arming, ``"bumpless"`` (the daemon's default: the
    #: rest pose's balance) or ``"zero"`` (the estimate learns the weight from 0).
    estimate_start: Literal["bumpless", "zero"] | None = None

    @model_validator(mode="after")
    def _gains_of_the_law(self) -> ControllerSection:
        needed = {"compact": ("kv", "kp", "km", "alpha", "n"), "pid": ("Kp", "Kv", "Ki")}
        mine = needed[self.kind]
        missing = [name for name in mine if getattr(self, name) is None]
        if missing:
            raise ValueError(f"the {self.kind} law needs {', '.join(missing)}")
        other = [name for law, names in needed.items() if law != self.kind for name in names
                 if name not in mine and getattr(self, name) is not None]
        if other:
            raise ValueError(f"the {self.kind} law has no {other[0]}")
        if self.kind != "compact" and self.estimate_start is not None:
            raise ValueError(f"the {self.kind} law has no estimate_start (law (29)'s setting)")
        return self

    def settings(self) -> dict[str, str]:
        """The daemon's law settings (``estimate_start`` if the file names it)."""
        return {} if self.estimate_start is None else {"estimate_start": self.estimate_start}

    def si_gains(self) -> dict[str, float]:
        """The daemon's gains (SI): N mm gains times 1e-3; km, alpha, n as they are."""
        names = ("kv", "kp", "km", "alpha", "n") if self.kind == "compact" else ("Kp", "Kv", "Ki")
        gains = {name: float(getattr(self, name)) * (1e-3 if name in N_MM_GAINS else 1.0)
                 for name in names}
        if self.kind == "compact":
            gains["gamma"] = 0.0
        return gains


class ProtocolSection(StrictTable):
    """``[protocol]``: each setpoint is one step from rest, repeated ``repeats`` times.

    Before every step the chambers are vented for ``rest_s`` (the plant settles under its
    load), then the daemon is armed with the goal set; the step lasts ``step_s``.
    """

    setpoints_rad: list[Annotated[float, Field(gt=0, le=2.0, allow_inf_nan=False)]]
    phi_rad: Finite = 0.0
    repeats: Annotated[int, Field(ge=1, le=20)] = 1
    step_s: Annotated[float, Field(gt=0, le=120, allow_inf_nan=False)]
    rest_s: Annotated[float, Field(ge=0.5, le=30, allow_inf_nan=False)] = 2.0
    #: The last this many seconds of a step measure its late swing (oscillation).
    late_window_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] = 3.0

    @model_validator(mode="after")
    def _window_fits(self) -> ProtocolSection:
        if not self.setpoints_rad:
            raise ValueError("setpoints_rad needs at least one setpoint")
        if 2 * self.late_window_s > self.step_s:
            raise ValueError("late_window_s must be at most half of step_s")
        return self


class ExperimentClaim(StrictTable):
    """``[[paper]]``: one thing the paper reports and the tolerance it is checked with.

    ``reference`` names another experiment: the quantity becomes this experiment's divided
    by the reference's (``compare = "ratio"``) or minus it (``"difference"``);
    ``max_theta_difference_rad`` always compares with ``reference`` (largest gap of theta).
    ``known_disagreement`` (a reason): labd's bench is expected to disagree with this claim;
    the table shows it, and the run fails if it ever agrees (the note would be stale).
    """

    quantity: str
    says: str
    value: Finite | None = None
    tolerance: NonNegative | None = None
    at_least: Finite | None = None
    at_most: Finite | None = None
    reference: str | None = None
    compare: Literal["ratio", "difference"] = "ratio"
    known_disagreement: str | None = None

    @model_validator(mode="after")
    def _bounded(self) -> ExperimentClaim:
        if self.quantity not in EXPERIMENT_QUANTITIES:
            known = ", ".join(sorted(EXPERIMENT_QUANTITIES))
            raise ValueError(f"unknown quantity {self.quantity!r}; one of {known}")
        if self.value is None and self.at_least is None and self.at_most is None:
            raise ValueError("a claim needs value (with tolerance) or at_least/at_most")
        if self.value is not None and self.tolerance is None:
            raise ValueError("a claim with value needs tolerance")
        if self.quantity == "max_theta_difference_rad" and self.reference is None:
            raise ValueError("max_theta_difference_rad needs reference = an experiment")
        return self

    def holds(self, measured: float) -> bool:
        """Whether labd's number agrees with the claim."""
        allowed = self.tolerance if self.tolerance is not None else 0.0
        return within_claim(measured, self.value, allowed, self.at_least, self.at_most)


class Experiment(StrictTable):
    """One experiment file."""

    title: str = ""
    figure: str
    #: Runs of the same ``panel`` are drawn together (default: the figure).
    panel: str = ""
    profile: str = "sim"
    #: Envelope the lab sets for this loading (a sagging loaded robot) [rad]; default: profile's.
    theta_min_rad: Finite | None = None
    mounting: MountingSection = MountingSection()
    load: LoadSection = LoadSection()
    controller: ControllerSection
    protocol: ProtocolSection
    paper: list[ExperimentClaim] = Field(default_factory=list)

    @property
    def panel_key(self) -> str:
        """Which drawing the experiment goes in."""
        return self.panel or self.figure


def load_experiment(path: str | Path) -> Experiment:
    """Read and validate an experiment file; ``ScenarioError`` names file and key."""
    path = Path(path)
    raw = read_toml(path)
    try:
        return Experiment.model_validate(raw)
    except ValidationError as exc:
        raise file_error(path, exc) from exc
