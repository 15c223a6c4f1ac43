"""TOML read with bounds checked before the parser sees the text.

tomllib recurses once per nested array or inline table and is quadratic in the length of a
dotted key, so a small hostile file can exhaust the stack or take seconds and gigabytes; labd's
own files (profiles, scenarios) are shallow and short. The bounds are far above anything labd
writes and far below what hurts.
"""

from __future__ import annotations

import tomllib
from typing import Any

MAX_TOML_BYTES = 1_000_000
MAX_TOML_NESTING = 32  # arrays and inline tables inside one another
MAX_TOML_KEY_CHARS = 256  # one key, dotted parts included, or one table header


class TomlBoundsError(ValueError):
    """The text exceeds a bound; the message says which and where."""


def _check_bounds(text: str) -> None:
    """Raise :class:`TomlBoundsError` if ``text`` is too large, too deep or has too long a key.

    A scan of the characters outside strings and comments: brackets and braces give the depth;
    a key runs from the start of a line (or an inline table's ``{`` or ``,``) to its ``=``.
    """
    if len(text.encode("utf-8", "surrogatepass")) > MAX_TOML_BYTES:
        raise TomlBoundsError(f"larger than {MAX_TOML_BYTES} bytes")
    open_brackets: list[str] = []
    quote, line_no, key_chars, in_key = "", 1, 0, True
    i, n = 0, len(text)
    while i < n:
        char = text[i]
        step = 1
        if quote:
            if char == "\\" and quote[0] == '"':
                step = 2
            elif text.startswith(quote, i):
                step, quote = len(quote), ""
            elif char == "\n":
                line_no += 1
            key_chars += in_key
        elif char in "\"'":
            quote = char * 3 if text.startswith(char * 3, i) else char
            step = len(quote)
            key_chars += in_key * step
        elif char == "#":
            while i + step < n and text[i + step] != "\n":
                step += 1
        elif char == "\n":
            line_no += 1
            if not open_brackets:
                key_chars, in_key = 0, True
        elif char == "=" and in_key:
            in_key = False
        elif char in "[{":
            open_brackets.append(char)
            if len(open_brackets) > MAX_TOML_NESTING:
                raise TomlBoundsError(f"line {line_no}: nested more than {MAX_TOML_NESTING} deep")
            if char == "{":
                key_chars, in_key = 0, True
        elif char in "]}":
            if open_brackets:
                open_brackets.pop()
        elif char == "," and open_brackets and open_brackets[-1] == "{":
            key_chars, in_key = 0, True
        elif in_key and not char.isspace():
            key_chars += 1
        if in_key and key_chars > MAX_TOML_KEY_CHARS:
            raise TomlBoundsError(
                f"line {line_no}: a key longer than {MAX_TOML_KEY_CHARS} characters")
        i += step


def loads_bounded(text: str) -> dict[str, Any]:
    """``tomllib.loads`` after the bounds check.

    Raises :class:`TomlBoundsError` for text out of bounds and ``tomllib.TOMLDecodeError`` for
    text that is not TOML; callers name the file.
    """
    _check_bounds(text)
    return tomllib.loads(text)
