"""Every command the README, the tutorials and the how-to guides show is run, or named.

Each fenced block of shell, Python or TOML on those pages carries a marker on the line before:

- ``<!-- docs-test: run -->``: run for real, in order, in one working folder per page (the
  repository's files linked into it), with the variables earlier blocks exported;
- ``<!-- docs-test: serve -->``: exports, then a command that starts the daemon: started in
  the background on a free port (its address replaces ``127.0.0.1:8000`` in later blocks);
- ``<!-- docs-test: emulated -->``: run for real against ``labd emulate``'s board and tracker,
  whose pseudo-terminals replace ``/dev/ttyACM0`` and ``/dev/ttyUSB0``;
- ``<!-- docs-test: file NAME -->``: the block is written to NAME in the working folder;
- ``<!-- docs-test: covered-by tests/PATH.py::TEST -->``: that test runs it (too slow, or it
  needs a container engine); the test must exist;
- ``<!-- docs-test: elsewhere -->``: each command is run by a running block of the same page,
  or by CI (``.ci/run``), as the README's first two are;
- ``<!-- docs-test: manual REASON -->``: needs what no test machine has (the package index,
  root and podman); the programs must exist and take the flags shown.

A block without a marker fails, so a page cannot show a command that nothing runs.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from served import free_port

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs" / "tutorials").glob("*.md")),
         *sorted((ROOT / "docs" / "how-to").glob("*.md"))]
CHECKED_LANGUAGES = {"sh", "bash", "shell", "console", "python", "toml"}
KINDS = {"run", "serve", "emulated", "file", "covered-by", "elsewhere", "manual"}
RUNNING = {"run", "serve", "emulated", "file"}
_FENCE = re.compile(r"^```(\S*)\s*$")
_MARKER = re.compile(r"^<!-- docs-test: (?P<kind>[a-z-]+)(?: (?P<argument>.*?))? -->$")
#: Top-level entries of the repository not linked into a page's working folder: what the
#: commands would write there must land in the folder, not in the checkout.
_NOT_LINKED = {".git", "data", "site"}


@dataclass(frozen=True)
class Block:
    page: Path
    line: int  # of the opening fence, 1-based
    language: str
    text: str
    kind: str | None
    argument: str

    def where(self) -> str:
        page = self.page.relative_to(ROOT) if self.page.is_relative_to(ROOT) else self.page
        return f"{page}:{self.line}"


def blocks(page: Path) -> list[Block]:
    """The page's fenced blocks (indented ones too), each with the marker above it, if any."""
    lines = page.read_text().splitlines()
    found = []
    index = 0
    while index < len(lines):
        opening = _FENCE.match(lines[index].strip())
        if not opening:
            index += 1
            continue
        indent = len(lines[index]) - len(lines[index].lstrip())
        end = index + 1
        while end < len(lines) and lines[end].strip() != "```":
            end += 1
        body = "\n".join(line[indent:] for line in lines[index + 1:end]) + "\n"
        previous = next((lines[k].strip() for k in range(index - 1, -1, -1)
                         if lines[k].strip()), "")
        marker = _MARKER.match(previous)
        found.append(Block(page, index + 1, opening[1], body,
                           marker["kind"] if marker else None,
                           (marker["argument"] or "") if marker else ""))
        index = end + 1
    return found


def checked(page: Path) -> list[Block]:
    return [b for b in blocks(page) if b.language in CHECKED_LANGUAGES]


def _page_id(page: Path) -> str:
    return str(page.relative_to(ROOT))


# -- every block is accounted for ------------------------------------------------------------


@pytest.mark.parametrize("page", PAGES, ids=_page_id)
def test_every_command_block_is_run_or_names_what_runs_it(page: Path) -> None:
    problems = []
    for block in checked(page):
        if block.kind is None:
            problems.append(f"{block.where()}: no <!-- docs-test: ... --> marker")
        elif block.kind not in KINDS:
            problems.append(f"{block.where()}: unknown marker {block.kind!r}")
        elif block.kind == "covered-by":
            path, _, name = block.argument.partition("::")
            source = ROOT / path
            if not name or not source.is_file():
                problems.append(f"{block.where()}: covered-by needs tests/PATH.py::TEST")
            elif not re.search(rf"^(async )?def {re.escape(name)}\(", source.read_text(), re.M):
                problems.append(f"{block.where()}: {block.argument} does not exist")
        elif block.kind == "manual":
            problems += _manual_problems(block)
        elif block.kind == "elsewhere":
            problems += _elsewhere_problems(block)
        elif block.kind == "file" and not block.argument:
            problems.append(f"{block.where()}: file needs a name")
    assert not problems, "\n".join(problems)


def _manual_problems(block: Block) -> list[str]:
    """A manual block's programs must exist and mention every flag shown."""
    problems = [] if block.argument else [f"{block.where()}: manual needs a reason"]
    for line in block.text.splitlines():
        words = shlex.split(line, comments=True)
        if not words:
            continue
        program = ROOT / words[0]
        if not program.is_file() or not os.access(program, os.X_OK):
            problems.append(f"{block.where()}: {words[0]} is not an executable of the checkout")
            continue
        source = program.read_text()
        problems += [f"{block.where()}: {words[0]} does not know {flag}"
                     for flag in words[1:] if flag.startswith("--") and flag not in source]
    return problems


def _elsewhere_problems(block: Block) -> list[str]:
    ran = "".join(b.text for b in checked(block.page) if b.kind in RUNNING)
    ci = (ROOT / ".ci" / "run").read_text()
    problems = []
    for line in block.text.splitlines():
        command = " ".join(shlex.split(line, comments=True))
        if command and command not in ran and f"exec {command}" not in ci:
            problems.append(f"{block.where()}: nothing on the page or in .ci/run runs {command}")
    return problems


def test_a_block_without_a_marker_is_found(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("Text.\n\n```sh\nlabd status\n```\n\n<!-- docs-test: run -->\n```sh\nls\n"
                    "```\n\n   ```python\n   print(1)\n   ```\n")
    found = checked(page)
    assert [(b.line, b.kind, b.text) for b in found] == [
        (3, None, "labd status\n"), (8, "run", "ls\n"), (12, None, "print(1)\n")]


# -- the running blocks run ------------------------------------------------------------------


def _setup_is_current() -> bool:
    """Whether ./scripts/setup viz would install nothing (as scripts/test leaves .venv)."""
    stamp = ROOT / ".venv" / ".labd-setup"
    if not stamp.is_file():
        return False
    recorded, _, extras = stamp.read_text().partition("\n")
    version = subprocess.run(["python3", "--version"], capture_output=True, text=True,
                             check=True).stdout
    hashed = b"".join(p.read_bytes() for p in
                      [ROOT / "pyproject.toml", ROOT / "setup.py",
                       *sorted((ROOT / "requirements").glob("*.txt"))]) + version.encode()
    return recorded == hashlib.sha256(hashed).hexdigest() and "viz" in extras.split()


class PageSession:
    """One reader going through one page: a working folder, the environment, the daemons."""

    def __init__(self, page: Path, workdir: Path) -> None:
        self.page = page
        self.workdir = workdir
        workdir.mkdir(exist_ok=True)
        for entry in ROOT.iterdir():
            if entry.name not in _NOT_LINKED:
                (workdir / entry.name).symlink_to(entry)
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("LABD_")}
        self.replacements: dict[str, str] = {}
        self.processes: list[subprocess.Popen[str]] = []
        self.log = workdir / "commands.log"

    def text(self, block: Block) -> str:
        text = block.text
        for old, new in self.replacements.items():
            text = text.replace(old, new)
        return text

    def run(self, block: Block, text: str | None = None) -> None:
        env_file = self.workdir / ".env-after"
        script = (f"set -euo pipefail\n{self.text(block) if text is None else text}\n"
                  f"env -0 > {shlex.quote(str(env_file))}\n")
        with subprocess.Popen(["bash", "-c", script], cwd=self.workdir, env=self.env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              start_new_session=True) as process:
            try:
                stdout, stderr = process.communicate(timeout=600)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)  # with whatever the block started
                stdout, stderr = process.communicate()
                raise AssertionError(f"{block.where()} still running after 600 s:\n"
                                     f"{stdout[-3000:]}\n{stderr[-3000:]}") from None
        done = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
        with self.log.open("a") as log:
            log.write(f"$ {block.where()}\n{done.stdout}{done.stderr}\n")
        assert done.returncode == 0, (
            f"{block.where()} exited {done.returncode}:\n{self.text(block)}\n"
            f"stdout:\n{done.stdout[-3000:]}\nstderr:\n{done.stderr[-3000:]}")
        pairs = env_file.read_bytes().split(b"\0")
        self.env = dict(p.decode().split("=", 1) for p in pairs if b"=" in p)

    def serve(self, block: Block) -> None:
        *exports, command = [line for line in self.text(block).splitlines() if line.strip()]
        if exports:
            self.run(block, "\n".join(exports))
        port = free_port()
        argv = [*shlex.split(command), "--port", str(port), "--no-viz", "--no-realtime"]
        with (self.workdir / "serve.log").open("w") as log:  # the child keeps its own copy
            process = subprocess.Popen(argv, cwd=self.workdir, env=self.env, stdout=log,
                                       stderr=subprocess.STDOUT, text=True,
                                       start_new_session=True)
        self.processes.append(process)
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            assert process.poll() is None, (
                f"{block.where()}: {command} exited {process.returncode}:\n"
                + (self.workdir / "serve.log").read_text()[-3000:])
            try:
                if httpx.get(f"{url}/api/status", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        else:
            raise AssertionError(f"{block.where()}: {command} did not answer in 120 s")
        self.replacements["http://127.0.0.1:8000"] = url

    def emulate(self) -> None:
        if "/dev/ttyACM0" in self.replacements:
            return
        labd = ROOT / ".venv" / "bin" / "labd"
        process = subprocess.Popen([str(labd), "emulate", "--profile", "emulated"],
                                   cwd=self.workdir, env=self.env, stdout=subprocess.PIPE,
                                   stderr=subprocess.DEVNULL, text=True,
                                   start_new_session=True)
        self.processes.append(process)
        assert process.stdout is not None
        ports = json.loads(process.stdout.readline())
        self.replacements["/dev/ttyACM0"] = ports["board"]
        self.replacements["/dev/ttyUSB0"] = ports["tracker"]

    def close(self) -> None:
        for process in reversed(self.processes):
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGINT)
                try:
                    process.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(process.pid, signal.SIGKILL)
                    process.wait(timeout=10)
            if process.stdout is not None:
                process.stdout.close()


@pytest.fixture
def session(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[PageSession]:
    reader = PageSession(request.param, tmp_path)
    try:
        yield reader
    finally:
        reader.close()


RUNNABLE_PAGES = [p for p in PAGES if any(b.kind in RUNNING for b in checked(p))]


@pytest.mark.timeout(900)
@pytest.mark.parametrize("session", RUNNABLE_PAGES, ids=_page_id, indirect=True)
def test_the_pages_commands_work_in_order(session: PageSession) -> None:
    page_blocks = checked(session.page)
    if any(b.kind == "serve" for b in page_blocks) and not _setup_is_current():
        pytest.skip(".venv is not set up for these dependencies: run ./scripts/setup test "
                    "(./scripts/serve would install into .venv while the tests use it)")
    if (any("make -C firmware lpc1768" in b.text for b in page_blocks)
            and shutil.which("arm-none-eabi-gcc") is None):
        pytest.skip("the LPC1768 build needs gcc-arm-none-eabi (./scripts/test installs it)")
    for block in page_blocks:
        if block.kind not in RUNNING:
            continue
        if block.kind == "file":
            (session.workdir / block.argument).write_text(block.text)
        elif block.kind == "serve":
            session.serve(block)
        elif block.kind == "emulated":
            session.emulate()
            session.run(block)
        else:
            assert block.language != "python", f"{block.where()}: run a script file instead"
            session.run(block)



def test_a_command_that_fails_fails_its_page(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("<!-- docs-test: run -->\n```sh\nexport GREETING=hello\n```\n\n"
                    "<!-- docs-test: run -->\n```sh\ntest \"$GREETING\" = hello\nexit 3\n```\n")
    reader = PageSession(page, tmp_path / "work")
    first, second = checked(page)
    reader.run(first)
    assert reader.env["GREETING"] == "hello"  # exports carry over to the next block
    with pytest.raises(AssertionError, match="exited 3"):
        reader.run(second)
