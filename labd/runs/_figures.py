"""Figures of a recorded run, in the layout of the paper's Figs. 8-11.

Stacked panels sharing the time axis (seconds from the run's first sample): tip rotation with
theta_d, control input with its terms, the disturbance estimate (or the PID's integral term),
joint angles when the run has them (simulated plant), chamber pressures. Events (setpoint and
controller changes, disturbance onsets, arm, e-stop, faults) are vertical dashed lines, as the
paper marks the disturbance onset in Fig. 11. matplotlib is imported only when a figure is drawn.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from labd.core import LabdError
from labd.runs._recorder import RunNotFound, read_events, read_samples

__all__ = ["EmptyRun", "event_time", "render_run_figures"]

_ESTIMATE_LABEL = {
    "d0": "disturbance estimate d0~",
    "mean": "mean estimate xi = G+ d^",
    "integral": "integral term Ki int(e)",
}
# Event kind -> line colour; kinds not listed are drawn grey.
_EVENT_COLOURS = {
    "setpoint": "tab:blue",
    "disturbance": "tab:red",
    "controller": "tab:purple",
    "fault": "tab:orange",
    "estop": "k",
}
_SKIPPED_EVENTS = {"running"}  # follows every arm within a few ticks: it would double the lines


class EmptyRun(LabdError, ValueError):
    """A run with no samples to draw."""


@dataclass(frozen=True)
class _Series:
    t: list[float]
    columns: dict[str, list[float]]
    text: dict[str, list[str]]

    def has(self, name: str) -> bool:
        return any(math.isfinite(v) for v in self.columns.get(name, ()))


def render_run_figures(run_dir: Path, out_dir: Path | None = None) -> list[Path]:
    """Draw the run in ``run_dir`` into ``out_dir/panels.png`` (default ``run_dir/figures``).

    Returns the files written. Raises :class:`~labd.runs.RunNotFound` if ``run_dir`` is not
    a run folder and :class:`EmptyRun` if it has no samples. A run still being recorded is
    drawn as far as it has been flushed. The PNG is replaced atomically.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "samples.csv").is_file():
        raise RunNotFound(f"{run_dir}: not a run folder (no samples.csv)")
    series = _load(run_dir)
    metadata = _metadata(run_dir)
    events = [e for e in read_events(run_dir) if e.get("kind") not in _SKIPPED_EVENTS]
    out_dir = run_dir / "figures" if out_dir is None else Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "panels.png"
    _draw(series, metadata, events, run_dir.name, path)
    return [path]


def _load(run_dir: Path) -> _Series:
    header, rows = read_samples(run_dir)
    if not rows:
        raise EmptyRun(f"run {run_dir.name} has no samples")
    numeric: dict[str, list[float]] = {name: [] for name in header}
    text: dict[str, list[str]] = {name: [] for name in header}
    for row in rows:
        for name in header:
            cell = row[name]
            text[name].append(cell)
            numeric[name].append(_float(cell))
    return _Series(t=numeric["t"], columns=numeric, text=text)


def _float(cell: str) -> float:
    try:
        return float(cell) if cell else math.nan
    except ValueError:
        return math.nan


def _metadata(run_dir: Path) -> dict[str, Any]:
    try:
        content = json.loads((run_dir / "metadata.json").read_text())
    except (OSError, ValueError):
        return {}
    return content if isinstance(content, dict) else {}


def _draw(
    series: _Series, metadata: dict[str, Any], events: list[dict[str, Any]], name: str,
    path: Path,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = series.t[0]
    t = [x - t0 for x in series.t]
    cols = series.columns
    q_names = [c for c in cols if c[:1] == "q" and c[1:].isdigit() and series.has(c)]
    q_names.sort(key=lambda c: int(c[1:]))
    n_panels = 5 if q_names else 4
    fig, axes = plt.subplots(n_panels, 1, figsize=(7, 2.1 * n_panels + 0.6), sharex=True)

    axes[0].plot(t, cols["theta"], label="theta")
    axes[0].plot(t, cols["theta_d"], color="k", linestyle="--", linewidth=0.8, label="theta_d")
    axes[0].set_ylabel("tip rotation [rad]")

    axes[1].plot(t, cols["u"], color="k", label="u")
    for column in sorted(c for c in cols if c.startswith("u_terms.") and series.has(c)):
        axes[1].plot(t, cols[column], linewidth=0.9, label=column.removeprefix("u_terms."))
    axes[1].set_ylabel("control input [N m]")
    axes[1].legend(loc="upper right", fontsize="small", ncol=2)

    kinds = sorted({k for k in series.text.get("estimate_kind", []) if k})
    if series.has("estimate"):
        axes[2].plot(t, cols["estimate"], color="tab:red")
    elif series.has("u_terms.integral"):
        axes[2].plot(t, cols["u_terms.integral"], color="tab:red")
        kinds = ["integral"]
    else:
        axes[2].text(0.5, 0.5, "no estimate in this run", transform=axes[2].transAxes,
                     ha="center", va="center", color="0.4")
    # The paper's name for one kind; a run that switched laws lists the kinds it had.
    label = _ESTIMATE_LABEL.get(kinds[0], kinds[0]) if len(kinds) == 1 else "estimate"
    if len(kinds) > 1:
        label += f" ({', '.join(kinds)})"
    axes[2].set_ylabel(label, fontsize="small")

    if q_names:
        for column in q_names:
            axes[3].plot(t, cols[column], label=column)
        axes[3].set_ylabel("joint angles [rad]")
        axes[3].legend(loc="lower right", ncol=3, fontsize="small")

    pressures = axes[-1]
    for i in range(3):
        column = f"pressures_bar.{i}"
        if column in cols:
            pressures.plot(t, cols[column], label=f"P{i}")
    pressures.set_ylabel("pressure [bar]")
    pressures.legend(loc="upper right", ncol=3, fontsize="small")
    pressures.set_xlabel("time [s]")

    labelled: set[str] = set()
    for event in events:
        x = event_time(event, t0)
        if x is None or not t[0] <= x <= t[-1]:
            continue
        kind = str(event.get("kind"))
        colour = _EVENT_COLOURS.get(kind, "0.5")
        for ax in axes:
            ax.axvline(x, color=colour, linestyle="--", linewidth=0.8)
        if kind not in labelled:  # one legend entry per kind of event
            labelled.add(kind)
            axes[0].plot([], [], color=colour, linestyle="--", linewidth=0.8, label=kind)
    axes[0].legend(loc="lower right", fontsize="small")
    for ax in axes:
        ax.grid(True, linewidth=0.3)
    fig.suptitle(_title(name, metadata), fontsize="medium")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    os.replace(tmp, path)


def event_time(event: dict[str, Any], t0: float) -> float | None:
    """When an event takes effect, on the plot's axis; a disturbance acts ``onset_s`` later."""
    t = event.get("t")
    if not isinstance(t, int | float) or isinstance(t, bool):
        return None
    detail = event.get("detail")
    if event.get("kind") == "disturbance" and isinstance(detail, dict):
        onset = detail.get("onset_s")
        if isinstance(onset, int | float) and not isinstance(onset, bool):
            t += onset
    return float(t) - t0


def _title(name: str, metadata: dict[str, Any]) -> str:
    controller = metadata.get("controller")
    kind = controller.get("kind") if isinstance(controller, dict) else controller
    simulated = metadata.get("simulated")
    badge = ("SIMULATED" if simulated else "REAL") if isinstance(simulated, bool) else ""
    parts = [f"run {name}", str(kind) if kind else "", str(metadata.get("profile") or ""), badge]
    title = "  ".join(p for p in parts if p)
    note = metadata.get("note")
    return f"{title}\n{note}" if note else title
