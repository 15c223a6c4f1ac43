"""The locks under requirements/ agree with pyproject.toml, with each other and with this venv.

A dependency added to pyproject.toml without a new lock, a lock edited by hand, or a venv that
holds something the lock does not are each caught here, offline, before a user installs it.
"""

from __future__ import annotations

import importlib.metadata
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[2]
LOCKS = ROOT / "requirements"
# The routes of scripts/setup: lock -> the extras it installs.
ROUTES = {"headless": (), "viz": ("viz",), "bluesky": ("bluesky",), "test": ("test",)}


@dataclass(frozen=True)
class Pin:
    name: str
    version: str
    marker: Marker | None
    hashes: tuple[str, ...]

    def applies(self) -> bool:
        return self.marker is None or self.marker.evaluate()


def read_lock(path: Path) -> list[Pin]:
    """Every pin of a lock written by ``uv pip compile --generate-hashes``."""
    pins = []
    for entry in re.split(r"\n(?=\S)", path.read_text()):
        head = entry.split("\\", 1)[0].strip()
        if not head or head.startswith("#"):
            continue
        requirement = Requirement(head)
        (spec,) = requirement.specifier
        assert spec.operator == "==", f"{path.name}: {head} is not an exact pin"
        pins.append(Pin(canonicalize_name(requirement.name), spec.version, requirement.marker,
                        tuple(re.findall(r"--hash=(sha256:[0-9a-f]{64})", entry))))
    return pins


def applicable(route: str) -> dict[str, Pin]:
    return {pin.name: pin for pin in read_lock(LOCKS / f"{route}.txt") if pin.applies()}


def wanted(extras: tuple[str, ...]) -> list[Requirement]:
    """pyproject.toml's requirements for ``extras`` (self-references followed), and the build's."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    own = canonicalize_name(project["project"]["name"])
    build = [Requirement(text) for text in project["build-system"]["requires"]]
    optional = project["project"]["optional-dependencies"]
    result, todo, seen = build, [*project["project"]["dependencies"]], set()
    todo += [text for extra in extras for text in optional[extra]]
    while todo:
        requirement = Requirement(todo.pop())
        if canonicalize_name(requirement.name) == own:
            for extra in requirement.extras - seen:
                seen.add(extra)
                todo += optional[extra]
            continue
        result.append(requirement)
    return [r for r in result if r.marker is None or r.marker.evaluate({"extra": ""})]


@pytest.mark.parametrize("route", ROUTES)
def test_every_dependency_is_pinned_within_its_range(route: str) -> None:
    pins = applicable(route)
    for requirement in wanted(ROUTES[route]):
        pin = pins.get(canonicalize_name(requirement.name))
        assert pin is not None, (f"{requirement} is not in requirements/{route}.txt: "
                                 "run scripts/upgrade-deps --keep")
        assert requirement.specifier.contains(pin.version, prereleases=True), \
            f"requirements/{route}.txt pins {pin.name}=={pin.version}, outside {requirement}"


@pytest.mark.parametrize("route", ROUTES)
def test_every_pin_has_its_hashes(route: str) -> None:
    for pin in read_lock(LOCKS / f"{route}.txt"):
        assert pin.hashes, f"requirements/{route}.txt: {pin.name} has no hash"


def test_a_package_has_one_version_on_every_route() -> None:
    test = applicable("test")
    for route in ("headless", "viz"):
        smaller = applicable(route)
        assert smaller.keys() <= test.keys(), f"{route}.txt holds what test.txt does not"
        for name, pin in smaller.items():
            assert (pin.version, pin.hashes) == (test[name].version, test[name].hashes), \
                f"{name}: {pin.version} in {route}.txt, {test[name].version} in test.txt"


def test_this_venv_holds_the_test_lock_and_nothing_else() -> None:
    installed = {canonicalize_name(dist.metadata["Name"]): dist.version
                 for dist in importlib.metadata.distributions()}
    installed.pop("labd"), installed.pop("pip", None)
    locked = {name: pin.version for name, pin in applicable("test").items()}
    assert installed == locked
