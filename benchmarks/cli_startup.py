"""How long `labd` commands take from the shell, start to exit, and what they import.

Run by hand:  .venv/bin/python benchmarks/cli_startup.py [--repeat 15] [--out FILE]
Times each command as a user's shell runs it (a new process of the installed `labd` script,
wall clock to exit) `--repeat` times after one unmeasured run: `labd --version`, `labd --help`,
`labd status` and `labd estop` against a `labd serve --profile sim` this script starts (the
e-stop is reset between runs), `labd --version` with LABD_COMMIT set (no git calls, as in a
wheel or the image), and `python -c pass` for the interpreter's own share. Reports
median, p90 and max per command, and the number of modules `-X importtime` saw each import,
and writes them as JSON (benchmarks/results/cli_startup.json). Target: `labd --version`
and `labd status` under 0.3 s median.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from _results import Result
from _serve import TOKEN, start_serve, wait_ready

LABD = Path(sys.executable).with_name("labd")
TARGET_S = 0.3


def _timed(command: list[str], env: dict[str, str]) -> float:
    started = time.perf_counter()
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=60)
    elapsed = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({result.returncode}): {result.stderr}")
    return elapsed


def _imports(command: list[str], env: dict[str, str]) -> int:
    """How many modules ``command`` imports (lines of ``-X importtime``)."""
    script = command[0] == str(LABD)
    argv = ([sys.executable, "-X", "importtime", "-m", "labd", *command[1:]] if script
            else [*command[:1], "-X", "importtime", *command[1:]])
    result = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=60)
    return sum(1 for line in result.stderr.splitlines() if line.startswith("import time:")) - 1


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=15)
    args = parser.parse_args()
    record = Result("cli_startup")
    proc, url, data = start_serve("sim")
    runtime = tempfile.mkdtemp(prefix="labd-bench-runtime-")
    # The command's own environment: where the daemon is, as a user would have it.
    env = dict(os.environ, LABD_URL=url, LABD_TOKEN=TOKEN, LABD_DATA_DIR=str(data),
               LABD_RUNTIME_DIR=runtime)
    try:
        async def ready() -> None:
            async with httpx.AsyncClient(base_url=url) as http:
                await wait_ready(http, 120.0)
        asyncio.run(ready())
        commands = {
            "python -c pass": [sys.executable, "-c", "pass"],
            "labd --version": [str(LABD), "--version"],
            "labd --help": [str(LABD), "--help"],
            "labd status": [str(LABD), "status"],
            "labd estop": [str(LABD), "estop"],
        }
        # A wheel or the image knows its commit without asking git (LABD_COMMIT): the
        # difference to "labd --version" is the two git calls a checkout makes.
        commands["labd --version (LABD_COMMIT set)"] = [str(LABD), "--version"]
        report: dict[str, dict[str, float | int]] = {}
        for name, command in commands.items():
            times = []
            run_env = dict(env, LABD_COMMIT="0" * 40) if "LABD_COMMIT" in name else env
            for i in range(args.repeat + 1):
                elapsed = _timed(command, run_env)
                if name == "labd estop":
                    httpx.post(f"{url}/api/estop/reset",
                               headers={"Authorization": f"Bearer {TOKEN}"}).raise_for_status()
                if i:  # the first run warms the page cache and the bytecode
                    times.append(elapsed)
            times.sort()
            report[name] = {"median_s": statistics.median(times),
                            "p90_s": times[int(0.9 * (len(times) - 1))], "max_s": times[-1],
                            "modules_imported": _imports(command, run_env)}
            print(f"{name:34} median {report[name]['median_s']:.3f} s  "
                  f"p90 {report[name]['p90_s']:.3f} s  max {report[name]['max_s']:.3f} s  "
                  f"{report[name]['modules_imported']} modules")
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    figures: dict[str, float] = {"target_s": TARGET_S, "repeat": args.repeat}
    for name, numbers in report.items():
        key = name.replace(" ", "_").replace("-", "").replace("(", "").replace(")", "")
        figures[f"{key}_median_s"] = round(numbers["median_s"], 4)
        figures[f"{key}_p90_s"] = round(numbers["p90_s"], 4)
        figures[f"{key}_modules_imported"] = numbers["modules_imported"]
    record.write(figures, notes="start-up of the command line; the bare interpreter's start "
                 "is the floor")


if __name__ == "__main__":
    main()
