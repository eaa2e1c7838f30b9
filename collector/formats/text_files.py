"""Reading an input file's text, and JSON/TOML documents: every way a file can be unreadable is one line."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from collector.errors import UserError, one_line
from collector.formats.output_paths import node_kind


def read_text(path: str | Path) -> str:
    """A text file's content (UTF-8, a BOM dropped); a missing, unreadable, binary or non-regular file
    (a folder, a device such as /dev/null, a FIFO) is one line."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder, not a file")
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if not path.is_file():
        kind = node_kind(path.stat().st_mode) or "special file"
        raise UserError(f"{path}: is a {kind}, not a regular file")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path.name}: not a text file (UTF-8): {exc.reason} at byte {exc.start}") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror or exc}") from None


def load_structured(path: str | Path, what: str) -> object:
    """A JSON (or, by suffix, TOML) document; bad syntax, NaN/Infinity tokens and nesting too deep for the
    parser are one line naming the file."""
    path = Path(path)
    text = read_text(path)
    try:
        if path.suffix.lower() == ".toml":
            return tomllib.loads(text)
        return json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path.name}:{exc.lineno}: not valid JSON ({what}): {exc.msg}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path.name}: not valid TOML ({what}): {one_line(exc)}") from None
    except RecursionError:
        raise UserError(f"{path.name}: nested too deeply to be a {what}") from None
    except ValueError as exc:  # _no_constant, an integer literal too long to convert
        raise UserError(f"{path.name}: {one_line(exc)} ({what})") from None


def _no_constant(token: str) -> float:
    raise ValueError(f"{token} is not a number JSON allows")
