"""``labd emulate``: ptys printed as one JSON line, real clients served, clean exit on signals."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
from collections.abc import Iterator

import pytest

from labd.hardware.board import BoardDriver, BoardState

# The sub-command's own module, so the test does not depend on how the CLI is wired.
RUNNER = (
    "import argparse, sys\n"
    "from labd.cli import _emulate\n"
    "parser = argparse.ArgumentParser(prog='labd')\n"
    "_emulate.register(parser.add_subparsers(dest='command', required=True))\n"
    "args = parser.parse_args(sys.argv[1:])\n"
    "sys.exit(args.handler(args))\n"
)


def start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", RUNNER, "emulate", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def first_line(process: subprocess.Popen[str], timeout_s: float = 10.0) -> str:
    assert process.stdout is not None
    readable, _, _ = select.select([process.stdout], [], [], timeout_s)
    assert readable, "labd emulate printed nothing"
    return process.stdout.readline()


@pytest.fixture
def emulate() -> Iterator[subprocess.Popen[str]]:
    process = start()
    yield process
    if process.poll() is None:
        process.kill()
    process.wait(5)
    for stream in (process.stdout, process.stderr):
        if stream is not None:
            stream.close()


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT])
async def test_prints_ports_serves_the_board_and_exits_cleanly(
    emulate: subprocess.Popen[str], stop_signal: signal.Signals
) -> None:
    ports = json.loads(first_line(emulate))
    assert set(ports) == {"tracker", "board"}
    assert all(os.path.exists(path) for path in ports.values())
    driver = await BoardDriver.open(ports["board"], watchdog_timeout_s=0.5)
    try:
        await driver.clear_faults()
        ack = await driver.set_voltages([1.0, 1.0, 0.0])
        assert ack.state is BoardState.ACTIVE
    finally:
        await driver.close()
    emulate.send_signal(stop_signal)
    assert emulate.wait(10) == 0
    assert emulate.stderr is not None and emulate.stderr.read() == ""


def test_a_bad_profile_is_reported_in_words() -> None:
    process = start("--profile", "no-such-rig")
    _, stderr = process.communicate(timeout=20)
    assert process.returncode == 2
    assert "labd emulate:" in stderr and "no-such-rig" in stderr
    assert "Traceback" not in stderr
