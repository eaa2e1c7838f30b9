"""Result files' I/O shared by tables, plans, session metadata and CSV outputs: durable (atomic) writing,
plausible-range limits, and reading and checking JSON documents. Whether an output path may be written
is the input layer's question (collector.formats.output_paths)."""

from __future__ import annotations

import builtins
import json
import os
import tempfile
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """A temporary file in the same folder, fsync, rename over path, fsync the folder: a crash leaves the
    old file or the new one, never half of one. Mode as open() would give (a replaced file keeps its own).
    Text is written as is (no newline translation), bytes as bytes (a table's binary companion)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _file_mode(path))  # mkstemp makes 0600; results are for the whole cell to read
        # IO[Any]: bytes go to a binary stream, str to a text one
        stream: IO[Any] = os.fdopen(fd, "wb") if isinstance(data, bytes) else os.fdopen(fd, "w", newline="")
        with stream as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def _file_mode(path: Path) -> int:
    """The mode open() would give a new file (0666 less the umask), or the replaced file's own mode."""
    try:
        return path.stat().st_mode & 0o777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


# ---- what an input file may hold ---------------------------------------------------------------
# Plausible magnitudes of measured values: a laser tracker reads metres, not light years (~80 m range),
# and an angle or a joint beyond these is a unit or export error. Beyond them the numerics (SVD, IK)
# would run on garbage, so the readers refuse such a value with its file, line and column.
POSITION_LIMIT_MM = 1e5
ANGLE_LIMIT_DEG = 1e4
JOINT_LIMIT_DEG = 3600.0


def read_json(path: str | Path, what: str) -> object:
    """A result file's JSON document (table, plan, session metadata); every way it can be unreadable —
    missing, binary, bad syntax, nesting too deep for the parser, an integer literal too long to convert
    — is one ValueError (FileNotFoundError when missing) naming the file and what it should be."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text())
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a text file ({exc.reason})") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply to be a {what}") from None
    except ValueError as exc:  # e.g. an integer literal too long to convert
        raise InputError(f"{path}: invalid JSON: {str(exc).splitlines()[0][:100]}") from None


INT_LIMIT = 2**63  # integers of a document fit 64 bits


def short(x: object) -> str:
    """A value for an error message, cut short (a huge integer or string stays one short line)."""
    big = isinstance(x, int) and not isinstance(x, bool) and abs(x) >= 10**30
    r = f"an integer of {len(str(x).lstrip('-'))} digits" if big else repr(x)
    return r if len(r) <= 60 else r[:57] + "..."


class DocChecker:
    """Type and range checks of a JSON document that name the file and the field in one line (tables,
    plans); subclasses add the checks of their own fields."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, field_: str, msg: str) -> InputError:
        return InputError(f"{self.where}: {field_ or 'top level'} {msg}")

    def key(self, d: dict[str, object], k: str, parent: str = "") -> object:
        if k not in d:
            raise self.fail(f"{parent}.{k}" if parent else k, "is missing")
        return d[k]

    def obj(self, x: object, f: str) -> dict[str, object]:
        if not isinstance(x, dict):
            raise self.fail(f, f"must be an object, got {type(x).__name__}")
        return x

    def list(self, x: object, f: str) -> list[object]:
        if not isinstance(x, list):
            raise self.fail(f, f"must be a list, got {type(x).__name__}")
        return x

    def num(self, x: object, f: str, limit: float = np.inf, lo: float = -np.inf) -> float:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise self.fail(f, f"must be a finite number, got {short(x)}")
        try:
            y = float(x)
        except OverflowError:
            raise self.fail(f, "is out of range (beyond a 64-bit float)") from None
        if not np.isfinite(y):
            raise self.fail(f, f"must be a finite number, got {short(x)}")
        if abs(y) > limit or y < lo:
            raise self.fail(f, f"is out of the plausible range ({y:.6g})")
        return y

    def str(self, x: object, f: str) -> str:
        if not isinstance(x, str):
            raise self.fail(f, f"must be a string, got {short(x)}")
        return x

    def int(self, x: object, f: builtins.str, lo: int = -INT_LIMIT) -> int:
        if isinstance(x, bool) or not isinstance(x, int):
            raise self.fail(f, f"must be an integer, got {short(x)}")
        if not lo <= x < INT_LIMIT:
            raise self.fail(f, f"is out of range (an integer from {lo} to 2^63 - 1), got {short(x)}")
        return x

    def vec(self, x: object, n: builtins.int, f: builtins.str, limit: float = np.inf) -> NDArray[np.float64]:
        if not isinstance(x, list) or len(x) != n:
            got = len(x) if isinstance(x, list) else type(x).__name__
            raise self.fail(f, f"must be a list of {n} numbers, got {got}")
        return np.array([self.num(v, f, limit) for v in x])
