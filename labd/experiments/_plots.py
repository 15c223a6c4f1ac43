"""PNG figures in the paper's Section 4.2 layout, every run of a panel overlaid.

(a) tip rotation, (b) the loading, (c) input, (d) the estimate (law (29)'s xi, or the PID's
integral term).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from labd.experiments._run import ExperimentResult


def _loading(result: ExperimentResult) -> str:
    experiment = result.experiment
    gravity = {"against_bending": "horizontal, bending up:\ngravity against the bending",
               "along_bending": "horizontal, bending down:\ngravity along the bending",
               "none": "no gravity in the bending plane"}[experiment.mounting.gravity]
    load = experiment.load
    mass = ("no tip mass" if load.attach == "never" else
            f"{1e3 * load.tip_mass_kg:g} g tip mass " +
            ("from the start" if load.attach == "start" else "attached at theta_d"))
    return f"{gravity}\n{mass}"


def _label(result: ExperimentResult) -> str:
    law = result.experiment.controller
    if law.kind == "pid":
        return f"PID Kp={law.Kp:g} Ki={law.Ki:g}"
    start = f" xi from {law.estimate_start}" if law.estimate_start == "zero" else ""
    return f"(29) kp={law.kp:g} alpha={law.alpha:g} n={law.n}{start}"


def plot_panel(title: str, results: list[ExperimentResult], path: Path) -> None:
    """One figure: the first step of every run in ``results``."""
    import matplotlib  # here, not at import: the control process never draws

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    (rotation, loading), (control, estimate) = axes
    loadings: list[str] = []
    for index, result in enumerate(results):
        step = result.steps[0]
        colour = f"C{index}"
        label = f"{_label(result)} ({result.name})"
        rotation.plot(step.t, step.theta, color=colour, linewidth=0.9, label=label)
        control.plot(step.t, 1e3 * step.u, color=colour, linewidth=0.9)
        estimate.plot(step.t, 1e3 * step.estimate, color=colour, linewidth=0.9)
        if step.attached_s:
            for ax in (rotation, control, estimate):
                ax.axvline(step.attached_s, color=colour, linestyle="--", linewidth=0.7)
        text = _loading(result)
        if text not in loadings:
            loadings.append(text)
    theta_d = results[0].steps[0].theta_d
    rotation.axhline(theta_d, color="k", linestyle=":", linewidth=0.8, label="theta_d")
    rotation.set_ylabel("(a) tip rotation theta [rad]")
    rotation.legend(loc="lower right", fontsize="x-small")
    loading.axis("off")
    loading.text(0.05, 0.95, "(b) loading\n\n" + "\n\n".join(loadings), va="top",
                 fontsize="small", transform=loading.transAxes)
    control.set_ylabel("(c) control input u [N mm]")
    estimate.set_ylabel("(d) xi = G+ d^  /  PID Ki int(e) [N mm]", fontsize="small")
    for ax in (rotation, control, estimate):
        ax.set_xlabel("time since arming [s]")
        ax.grid(True, linewidth=0.3)
    fig.suptitle(f"{title}: labd's sim bench through the daemon's 40 Hz loop", fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
