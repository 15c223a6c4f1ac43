"""`labd` starts without loading what a command does not use; every command says what it does.

How long a start takes is measured by benchmarks/cli_startup.py, not here: these tests check
the reason it is quick (which modules a start imports), which load on the machine cannot
change.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading

from labd.cli import build_parser
from labd.rig import announce_if_slow

#: Modules a command that does not use them must not pay for (each costs 0.1 s to seconds).
HEAVY = ("numpy", "scipy", "numba", "matplotlib", "pydantic", "fastapi", "httpx", "serial",
         "websockets", "mcap", "labd.emulators", "labd.daemon", "labd.plant", "labd.model",
         "labd.hardware", "labd.scenarios", "labd.sweep", "labd.client")


def _imported_by(argv: list[str]) -> list[str]:
    """The heavy modules loaded by ``labd ARGV`` (run in a fresh interpreter)."""
    script = (
        "import sys\n"
        "from labd.cli import main\n"
        f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
        f"heavy = {HEAVY!r}\n"
        "print(__import__('json').dumps(sorted(m for m in sys.modules if m in heavy)))\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    loaded: list[str] = json.loads(result.stdout.strip().splitlines()[-1])
    return loaded


def test_labd_version_loads_no_heavy_module() -> None:
    assert _imported_by(["--version"]) == []


def test_the_help_of_every_command_loads_no_heavy_module() -> None:
    assert _imported_by(["--help"]) == []
    assert _imported_by(["setpoint", "--help"]) == []


def test_labd_status_loads_the_client_and_nothing_of_the_daemon() -> None:
    # No daemon at that port: the command fails, after importing what it needs.
    loaded = _imported_by(["status", "--url", "http://127.0.0.1:9"])
    assert "labd.client" in loaded and "httpx" in loaded
    assert not {"numpy", "numba", "labd.daemon", "labd.emulators", "labd.plant"} & set(loaded)


def test_labd_version_prints_the_build() -> None:
    from labd import __version__

    result = subprocess.run([sys.executable, "-m", "labd", "--version"], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0 and result.stdout.startswith(f"labd {__version__} (commit ")


def _commands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_command_has_a_summary_and_a_description() -> None:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    summaries = {choice.dest: choice.help for choice in action._choices_actions}
    commands = _commands()
    assert {"setpoint", "controller", "record", "estop", "warm", "status"} <= set(commands)
    for name, command in commands.items():
        assert summaries.get(name), f"labd {name} has no line in labd --help"
        assert command.description and len(command.description) > 20, \
            f"labd {name} --help has no description"


def test_no_command_points_a_user_at_the_readme() -> None:
    for name, command in _commands().items():
        text = command.format_help()
        assert "README" not in text, f"labd {name} --help mentions the README"


def test_a_slow_step_says_what_it_is_and_when_it_is_done() -> None:
    said: list[str] = []
    spoken = threading.Event()

    def say(line: str) -> None:
        said.append(line)
        spoken.set()

    def slow() -> int:  # lasts until it has been announced
        assert spoken.wait(30)
        return 7

    assert announce_if_slow(slow, say, "compiling", "once", after_s=0.0) == 7
    assert said[0] == "compiling (once) ..." and said[-1].startswith("compiling: done in ")


def test_a_quick_step_says_nothing() -> None:
    said: list[str] = []
    assert announce_if_slow(lambda: 1, said.append, "compiling", after_s=60.0) == 1
    assert said == []


def test_labd_warm_readies_both_compiled_parts() -> None:
    result = subprocess.run([sys.executable, "-m", "labd", "warm"], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    err = result.stderr
    assert "labd warm: the simulator's kernel is ready" in err
    assert "labd warm: the sweep's integrator is ready" in err
