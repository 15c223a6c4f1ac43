"""What a sweep varies: ``--set KEY=V1,V2,...`` over a base scenario, as a grid or at random.

Overrides go into the parsed TOML before validation, so any dotted key the scenario schema
has can be swept, and a misspelt key is refused by the same validation that refuses it in a
file (``controller.alhpa: unknown key``). Each variant is validated by the function
``load_scenario`` validates a file's contents with, so the sweep accepts exactly what
``labd simulate`` accepts.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import math
import re
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from labd.core import ConfigError, ScenarioError
from labd.scenarios import Scenario, load_scenario, validate_scenario

Value = bool | int | float | str
#: The most variants one sweep may run: about a day on two cores at the default solver's pace.
MAX_VARIANTS = 100_000


@dataclass(frozen=True)
class SweptKey:
    """One ``--set``: a dotted key and its values, or a range ``LO:HI`` for ``--random``."""

    key: str
    values: tuple[Value, ...] = ()
    low: float | None = None
    high: float | None = None

    @property
    def is_range(self) -> bool:
        """Whether values are drawn from ``[low, high]`` instead of listed."""
        return self.low is not None


@dataclass(frozen=True)
class Variant:
    """One point of the sweep: its position, its overrides and the validated scenario."""

    index: int
    overrides: dict[str, Value]
    scenario: Scenario


_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")


def _parse_value(text: str, where: str) -> Value:
    text = text.strip()
    if not text:
        raise ConfigError("--set", where, "empty value")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string such as kind = tip_force
    if not isinstance(value, bool | int | float | str):
        raise ConfigError("--set", where, f"{text!r}: only numbers, strings and booleans")
    return value


def parse_set(text: str) -> SweptKey:
    """``KEY=V1,V2,...``, ``KEY=LO:HI:COUNT`` (COUNT points, ends included) or ``KEY=LO:HI``."""
    key, sep, rest = text.partition("=")
    key = key.strip()
    if not sep or not _KEY.match(key):
        raise ConfigError("--set", key or text, "expected KEY=V1,V2,... with a dotted KEY")
    parts = rest.split(":")
    if len(parts) in (2, 3) and "," not in rest:
        ends = [_parse_value(p, key) for p in parts]
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in ends):
            raise ConfigError("--set", key, f"{rest!r}: a range needs numbers LO:HI[:COUNT]")
        low, high = float(ends[0]), float(ends[1])
        if not (math.isfinite(low) and math.isfinite(high)) or high < low:
            raise ConfigError("--set", key, f"{rest!r}: a range needs finite LO <= HI")
        if len(parts) == 2:
            return SweptKey(key, (), low, high)
        count = ends[2]
        if not isinstance(count, int) or count < 1:
            raise ConfigError("--set", key, f"{rest!r}: COUNT must be a whole number >= 1")
        if count > MAX_VARIANTS:
            raise ConfigError("--set", key, f"{rest!r}: COUNT {count} is more than the "
                              f"{MAX_VARIANTS} variants a sweep may run")
        integral = all(isinstance(x, int) for x in ends[:2]) and (
            count == 1 or (high - low) % (count - 1) == 0)
        points = np.linspace(low, high, count)
        values: tuple[Value, ...] = tuple(round(v) if integral else float(v) for v in points)
        return SweptKey(key, values)
    values = tuple(_parse_value(v, key) for v in rest.split(","))
    return SweptKey(key, values)


def apply_overrides(raw: dict[str, Any], overrides: dict[str, Value]) -> dict[str, Any]:
    """A copy of the parsed TOML with each dotted key set (tables are created as needed)."""
    result: dict[str, Any] = copy.deepcopy(raw)
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        table = result
        for depth, part in enumerate(parts[:-1]):
            nested = table.setdefault(part, {})
            if not isinstance(nested, dict):
                raise ConfigError("--set", dotted,
                                  f"{'.'.join(parts[: depth + 1])} is a value, not a table")
            table = nested
        table[parts[-1]] = value
    return result


class SweepSpec:
    """A base scenario file and what to vary in it."""

    def __init__(self, base: Path, keys: list[SweptKey], random: int | None = None,
                 seed: int = 0) -> None:
        self.base = Path(base)
        self.keys = keys
        self.random = random
        self.seed = seed
        names = [k.key for k in keys]
        if len(set(names)) != len(names):
            raise ConfigError("--set", next(k for k in names if names.count(k) > 1),
                              "set more than once")
        if random is None and any(k.is_range for k in keys):
            ranged = next(k for k in keys if k.is_range)
            raise ConfigError("--set", ranged.key,
                              "LO:HI draws at random: add --random N, or give LO:HI:COUNT")
        if random is not None and random < 1:
            raise ConfigError("--random", "", "needs at least one variant")
        if random is not None and random > MAX_VARIANTS:
            raise ConfigError("--random", "", f"{random} variants is more than the "
                              f"{MAX_VARIANTS} a sweep may run")
        if seed < 0:
            raise ConfigError("--seed", "", f"{seed}: a seed is a whole number >= 0")
        if random is None and (count := math.prod(len(k.values) for k in keys)) > MAX_VARIANTS:
            raise ConfigError("--set", "", f"the grid would make {count} variants, more than "
                              f"the {MAX_VARIANTS} a sweep may run: fewer values, or --random N")
        load_scenario(self.base)  # the base itself must be valid
        self.text = self.base.read_bytes()
        self.raw: dict[str, Any] = tomllib.loads(self.text.decode())

    def identity(self) -> dict[str, Any]:
        """What makes two sweeps the same one (for ``--resume``)."""
        return {
            "base": str(self.base),
            "base_sha256": hashlib.sha256(self.text).hexdigest(),
            "sets": [[k.key, list(k.values), k.low, k.high] for k in self.keys],
            "random": self.random,
            "seed": self.seed,
        }

    def points(self) -> Iterator[dict[str, Value]]:
        """The overrides of every variant, in order."""
        if self.random is None:
            for combination in itertools.product(*(k.values for k in self.keys)):
                yield dict(zip((k.key for k in self.keys), combination, strict=True))
            return
        rng = np.random.default_rng(self.seed)
        for _ in range(self.random):
            point: dict[str, Value] = {}
            for k in self.keys:
                if k.is_range:
                    assert k.low is not None and k.high is not None
                    point[k.key] = float(rng.uniform(k.low, k.high))
                else:
                    point[k.key] = k.values[int(rng.integers(len(k.values)))]
            yield point

    def count(self) -> int:
        """How many variants the sweep has."""
        if self.random is not None:
            return self.random
        return math.prod(len(k.values) for k in self.keys)

    def variants(self) -> list[Variant]:
        """Every variant, validated; the first invalid one raises ``ScenarioError``."""
        result = []
        for index, overrides in enumerate(self.points()):
            try:
                scenario = validate_scenario(apply_overrides(self.raw, overrides), self.base)
            except ScenarioError as exc:
                where = ", ".join(f"{k}={v}" for k, v in overrides.items())
                raise ScenarioError(self.base, exc.key, f"{exc.problem} (with {where})") from exc
            result.append(Variant(index, overrides, scenario))
        return result
