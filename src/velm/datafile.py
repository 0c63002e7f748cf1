"""Reading small data files (cards, grids) given by a user: size, encoding and parser failures as velm errors."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import yaml

__all__ = ["MAX_FILE_BYTES", "MAX_BRACKET_NESTING", "existing_file", "is_file", "read_text_file", "bracket_nesting",
           "parse_data"]

#: the largest data file read (bytes)
MAX_FILE_BYTES = 1_000_000
#: the deepest nesting of [ ] and { } accepted (the parsers recurse on it)
MAX_BRACKET_NESTING = 32


def is_file(path: Any) -> bool:
    """Whether ``path`` names an existing regular file; False (never an exception) for names the OS refuses."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError, TypeError):  # too long, NUL byte, not a path at all
        return False


def existing_file(path: Any, error: type[Exception], what: str) -> Path:
    """``path`` as a Path to an existing file, or ``error`` saying why not."""
    if not isinstance(path, (str, Path)):
        raise error(f"the {what} must be a path, got {type(path).__name__}")
    if not is_file(path):
        raise error(f"no such {what}: {str(path)[:300]}")
    return Path(path)


def read_text_file(p: Path, error: type[Exception], what: str, max_bytes: int = MAX_FILE_BYTES) -> str:
    """The UTF-8 text of a small data file, or ``error`` naming the file (unreadable, too large, binary)."""
    try:
        with open(p, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"{p}: cannot read the {what}: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise error(f"{p}: the {what} is larger than {max_bytes} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{p}: the {what} is not UTF-8 text (byte {exc.start}): is it a binary file?") from None
    if "\x00" in text:
        raise error(f"{p}: the {what} contains NUL characters: is it a binary file?")
    return text


def bracket_nesting(text: str) -> int:
    """The deepest nesting of [ ] and { } in ``text`` (quotes ignored: an upper bound for YAML, TOML, JSON)."""
    depth = deepest = 0
    for ch in text:
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(0, depth - 1)
    return deepest


def parse_data(text: str, suffix: str, error: type[Exception], source: str) -> Any:
    """YAML, TOML or JSON text as plain data, every parser failure (and deep nesting) an ``error``."""
    if bracket_nesting(text) > MAX_BRACKET_NESTING:
        raise error(f"{source}: nested more than {MAX_BRACKET_NESTING} levels of [ ] or {{ }}")
    try:
        if suffix in (".yaml", ".yml"):
            return yaml.safe_load(text)
        if suffix == ".toml":
            return tomllib.loads(text)
        if suffix == ".json":
            return json.loads(text)
    # ValueError covers JSON errors, huge integers and YAML's impossible dates; RecursionError deep block nesting
    except (yaml.YAMLError, tomllib.TOMLDecodeError, ValueError, TypeError, RecursionError) as exc:
        detail = str(exc) if not isinstance(exc, RecursionError) else "nested too deeply"
        raise error(f"{source}: cannot be read: {detail}") from None
    raise error(f"{source}: unknown format {suffix!r}: use .yaml, .toml or .json")


def parse_json_text(text: Any, error: type[Exception], what: str) -> Any:
    """The JSON text (or UTF-8 bytes) of a ``what`` ("model file", "controller file") as plain data; not text,
    not UTF-8, nested too deeply or not valid JSON are an ``error`` saying which."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise error(f"{what} is not UTF-8 text (byte {exc.start})") from None
    if not isinstance(text, str):
        raise error(f"a {what}'s text must be a string, got {type(text).__name__}")
    if bracket_nesting(text) > MAX_BRACKET_NESTING:
        raise error(f"{what} is nested more than {MAX_BRACKET_NESTING} levels deep")
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, or an integer with too many digits
        raise error(f"{what} is not valid JSON: {exc}") from None
