"""``labd simulate`` and ``labd reproduce``: offline runs of scenario and experiment files."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from labd.core import ConfigError, shipped_data_dir

#: Where ``labd reproduce`` writes without ``--out`` (in the current folder), and with
#: ``--experiments``.
DEFAULT_OUT = Path("labd-reproduce")
DEFAULT_EXPERIMENTS_OUT = Path("labd-reproduce-experiments")
#: Where the docs explain the table and its known disagreements.
DOCS_PAGE = "docs/how-to/reproduce.md"


def register(subparsers: Any) -> None:
    """Add the ``simulate`` and ``reproduce`` sub-commands."""
    simulate = subparsers.add_parser(
        "simulate", help="run one scenario file offline, as fast as the machine allows",
        description="Runs one scenario file (plant, law, setpoint, disturbance) offline, as "
        "fast as the machine allows, writes DIR/trajectory.csv, DIR/summary.json and "
        "DIR/panels.png, and prints the summary's main numbers as JSON.")
    simulate.add_argument("scenario", type=Path, help="scenario TOML file")
    simulate.add_argument("--out", type=Path, required=True, help="output folder")
    simulate.set_defaults(handler=_simulate)
    again = subparsers.add_parser(
        "reproduce", help="run one scenario per panel of the paper's simulation figures "
        "(--experiments: its Section 4.2 experiments on the sim bench)",
        description="Runs one scenario per panel of the paper's simulation figures (or, with "
        "--experiments, its Section 4.2 experiments through the daemon's loop on the sim "
        "profile), writes each run's figures and data under --out, prints a table of every "
        f"quantity against the paper's and exits 1 if one disagrees. {DOCS_PAGE} in the docs "
        "explains the table.")
    again.add_argument("--out", type=Path, default=None,
                       help=f"folder for the figures and data (default ./{DEFAULT_OUT}, with "
                       f"--experiments ./{DEFAULT_EXPERIMENTS_OUT})")
    experiments = shipped_data_dir("scenarios/experiments")
    again.add_argument("--experiments", action="store_true",
                       help="the paper's experiments (Figs. 8-12, C2, C3) through the daemon's "
                       f"loop on the sim profile (files in {experiments})")
    again.add_argument("--only", nargs="+", default=None, metavar="NAME",
                       help="with --experiments: only these experiments (and their references)")
    again.add_argument("--scenarios", type=Path, default=None,
                       help="scenario folder (default: the paper's, "
                       f"{shipped_data_dir('scenarios/paper')}; with "
                       "--experiments, the experiment folder)")
    again.add_argument("--workers", type=int, default=2, help="parallel simulations")
    again.set_defaults(handler=_reproduce)


def _simulate(args: argparse.Namespace) -> int:
    from labd.scenarios import load_scenario, run_scenario, write_outputs

    try:
        scenario = load_scenario(args.scenario)
    except ConfigError as exc:
        print(f"labd simulate: {exc}", file=sys.stderr)
        return 2
    if args.out.exists() and not args.out.is_dir():
        print(f"labd simulate: --out {args.out} is a file; name a folder", file=sys.stderr)
        return 2
    result = run_scenario(scenario)
    write_outputs(result, args.out)
    summary = result.summary
    if summary["status"] == "diverged":
        print(f"labd simulate: {args.scenario}: diverged at t = {summary['diverged_at_s']:.4g} s: "
              f"{summary['diverged_reason']} (outputs up to there in {args.out})", file=sys.stderr)
        return 1
    if summary["status"] == "solver_failed":
        print(f"labd simulate: {args.scenario}: the solver gave up at t = "
              f"{summary['solver_failed_at_s']:.4g} s, not a divergence: "
              f"{summary['solver_failure']} (outputs up to there in {args.out})", file=sys.stderr)
        return 1
    print(json.dumps({k: summary[k] for k in (
        "overshoot_pct", "settling_time_s", "final_theta_rad", "estimate_final", "solver_wall_s"
    )}))
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    if args.out is None:
        args.out = DEFAULT_EXPERIMENTS_OUT if args.experiments else DEFAULT_OUT
    if args.out.exists() and not args.out.is_dir():
        print(f"labd reproduce: --out {args.out} is a file; name a folder", file=sys.stderr)
        return 2
    if args.experiments:
        return _reproduce_experiments(args)
    if args.only is not None:
        print("labd reproduce: --only needs --experiments", file=sys.stderr)
        return 2
    from labd.scenarios import format_table, reproduce

    try:
        rows = reproduce(args.scenarios, args.out, workers=args.workers)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"labd reproduce: {exc}", file=sys.stderr)
        return 2
    print(format_table(rows))
    for name, note in {r.scenario: r.note for r in rows if r.diverged}.items():
        print(f"{name}: diverged {note}; its claims count as failures")
    for name, note in {r.scenario: r.note for r in rows if r.solver_failed}.items():
        print(f"{name}: the solver gave up {note}; its claims count as failures")
    failed = [r for r in rows if not r.agrees]
    print(f"\n{len(rows) - len(failed)} of {len(rows)} reported quantities agree with the paper")
    print(f"figures and data in {args.out.absolute()}; the table is explained in the docs "
          f"({DOCS_PAGE})")
    return 1 if failed else 0


def _reproduce_experiments(args: argparse.Namespace) -> int:
    # Here, not at the top: every labd command would otherwise load the daemon's loop.
    from labd.experiments import format_experiment_table, reproduce_experiments

    try:
        rows = reproduce_experiments(args.scenarios, args.out, workers=args.workers,
                                     only=args.only)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"labd reproduce: {exc}", file=sys.stderr)
        return 2
    print(format_experiment_table(rows))
    failed = [r for r in rows if not r.ok]
    known = [r for r in rows if r.known and r.ok]
    print(f"\n{sum(r.agrees and not r.known for r in rows)} of {len(rows)} reported quantities "
          f"agree with the paper; {len(known)} known disagreement(s), explained in the docs "
          f"({DOCS_PAGE})")
    for row in rows:
        if row.known:
            print(f"{row.experiment}: {row.quantity}: {row.known}"
                  + ("; it now agrees: the note is stale" if row.agrees else ""))
    print(f"figures and runs in {args.out.absolute()}")
    return 1 if failed else 0
