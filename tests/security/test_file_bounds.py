"""Hostile TOML files: refused before parsing, fast, with one line naming the file.

tomllib recurses per nesting level and is quadratic in a dotted key's length: unbounded, a
50 000-deep array is a RecursionError traceback and a 40 KB dotted key takes seconds and
gigabytes. The files are made here, as an attacker would write them.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from labd.core import MAX_TOML_KEY_CHARS, MAX_TOML_NESTING, TomlBoundsError, loads_bounded
from labd.profiles import load_profile
from labd.scenarios import load_scenario

LABD = Path(sys.executable).with_name("labd")
ROOT = Path(__file__).resolve().parents[2]

HOSTILE = {
    "deep_array": "a = " + "[" * 50_000 + "]" * 50_000 + "\n",
    "deep_inline_tables": "a = " + "{b = " * 5_000 + "1" + "}" * 5_000 + "\n",
    "long_dotted_key": "x" + ".y" * 20_000 + " = 1\n",
    "long_table_header": "[" + "t." * 20_000 + "u]\n",
    "long_key_in_an_inline_table": "t = {" + "k." * 20_000 + "k = 1}\n",
}


@pytest.mark.parametrize("name", HOSTILE)
def test_a_hostile_profile_is_one_line_naming_the_file(tmp_path: Path, name: str) -> None:
    path = tmp_path / f"{name}.toml"
    path.write_text(HOSTILE[name])
    result = subprocess.run([str(LABD), "serve", "--profile", str(path), "--no-viz"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr[-2000:]
    assert str(path) in lines[0] and "refused before parsing" in lines[0]


@pytest.mark.parametrize("name", HOSTILE)
def test_a_hostile_scenario_is_refused_naming_the_file(tmp_path: Path, name: str) -> None:
    path = tmp_path / f"{name}.toml"
    path.write_text(HOSTILE[name])
    with pytest.raises(ValueError, match="refused before parsing") as caught:
        load_scenario(path)
    assert str(path) in str(caught.value)


def test_every_shipped_file_is_within_the_bounds_and_parses_the_same() -> None:
    shipped = [*ROOT.glob("hardware_profiles/*.toml"), *ROOT.glob("scenarios/**/*.toml")]
    assert len(shipped) > 10
    for path in shipped:
        text = path.read_text()
        assert loads_bounded(text) == tomllib.loads(text), path


def test_the_bounds_are_where_they_say() -> None:
    at_limit = "a = " + "[" * MAX_TOML_NESTING + "]" * MAX_TOML_NESTING
    assert loads_bounded(at_limit) == tomllib.loads(at_limit)
    with pytest.raises(TomlBoundsError, match=f"nested more than {MAX_TOML_NESTING} deep"):
        loads_bounded("a = " + "[" * (MAX_TOML_NESTING + 1) + "]" * (MAX_TOML_NESTING + 1))
    key = "k" * MAX_TOML_KEY_CHARS
    assert loads_bounded(f"{key} = 1") == {key: 1}
    with pytest.raises(TomlBoundsError, match="line 2: a key longer than"):
        loads_bounded(f"ok = 1\n{key}k = 1")
    # Strings and comments are not keys or brackets, however long or bracketed.
    text = f's = "{"[" * 1000}"\n# {"{" * 1000}\nm = """\n{"]" * 1000}\n"""\n'
    assert loads_bounded(text) == tomllib.loads(text)


def test_a_profile_within_the_bounds_still_loads() -> None:
    assert load_profile("sim").name == "sim"
