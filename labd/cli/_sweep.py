"""``labd sweep``: many variants of one scenario, locally on every core or on a Dask cluster."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from labd.core import ConfigError


def register(subparsers: Any) -> None:
    """Add the ``sweep`` sub-command."""
    sweep = subparsers.add_parser(
        "sweep", help="run many variants of a scenario file (a grid or random draws)",
        description="Vary dotted scenario keys over a grid (KEY=V1,V2,... or LO:HI:COUNT) or "
                    "at random (KEY=LO:HI with --random N) and write DIR/results.csv, "
                    "DIR/results.parquet and DIR/map.png.")
    sweep.add_argument("base", type=Path, help="base scenario TOML file")
    sweep.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUES",
                       help="a dotted key and its values, e.g. controller.alpha=1,5,10 or "
                            "disturbance.value=-0.2:0:5 (repeatable)")
    sweep.add_argument("--random", type=int, default=None, metavar="N",
                       help="draw N variants at random instead of the full grid")
    sweep.add_argument("--seed", type=int, default=0, help="random seed (with --random)")
    sweep.add_argument("--workers", type=int, default=None,
                       help="local processes (default: every core)")
    sweep.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run on this Dask distributed scheduler (tcp://HOST:PORT)")
    sweep.add_argument("--resume", action="store_true",
                       help="continue the sweep in DIR, skipping the variants it finished")
    sweep.add_argument("--engine", choices=("auto", "scenario"), default="auto",
                       help="auto batches continuous-PID variants of one model size; "
                            "scenario runs each through labd simulate's solver")
    sweep.add_argument("--metric", default="overshoot_pct", help="the map's metric")
    sweep.add_argument("--map-keys", default=None, metavar="X,Y",
                       help="the map's two keys (default: the first two --set keys)")
    sweep.add_argument("--out", type=Path, required=True, help="output folder")
    sweep.set_defaults(handler=_sweep)


def _sweep(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except KeyboardInterrupt:  # landing after the variants, as the tables or the map are written
        print(_INTERRUPTED, file=sys.stderr)
        return 130


_INTERRUPTED = "labd sweep: interrupted; the finished rows are kept, --resume continues"


def _run(args: argparse.Namespace) -> int:
    from labd.sweep import SweepSpec, parse_set, run_sweep, write_map

    try:
        if not args.sets:
            raise ConfigError("--set", "", "give at least one --set KEY=V1,V2,...")
        if args.workers is not None and args.workers < 1:
            raise ConfigError("--workers", "", "needs at least 1")
        keys = [parse_set(text) for text in args.sets]
        map_keys = [k.key for k in keys[:2]]
        if args.map_keys is not None:
            map_keys = [k.strip() for k in args.map_keys.split(",")]
            unknown = [k for k in map_keys if k not in {s.key for s in keys}]
            if len(map_keys) != 2 or unknown:
                raise ConfigError("--map-keys", ",".join(unknown) or args.map_keys,
                                  "needs two of the swept keys")
        spec = SweepSpec(args.base, keys, args.random, args.seed)
        report = run_sweep(spec, args.out, workers=args.workers, scheduler=args.scheduler,
                           resume=args.resume, engine=args.engine)
    except (ConfigError, OSError) as exc:
        print(f"labd sweep: {exc}", file=sys.stderr)
        return 2
    if len(map_keys) == 2 and report.rows:
        others = [k.key for k in keys if k.key not in map_keys]
        title = f"{args.base.name}: {args.metric}" + (
            f", worst over {', '.join(others)}" if others else "")
        write_map(report.rows, map_keys[0], map_keys[1], args.metric, args.out / "map.png",
                  title=title, gridded=args.random is None)
    diverged = sum(1 for r in report.rows if r.get("status") == "diverged")
    print(f"labd sweep: {report.finished} of {report.total} variants ran ({diverged} diverged, "
          f"{report.errors} errors) -> {args.out}", file=sys.stderr)
    if report.interrupted:
        print(_INTERRUPTED, file=sys.stderr)
        return 130
    return 0 if report.finished == report.total else 1
