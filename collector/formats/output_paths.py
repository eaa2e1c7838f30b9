"""Where an output may be written, checked before anything is read or computed, and the checked write.

Overwriting an ordinary file is normal; everything that would lose data or replace something that is no
file of ours is refused with one line."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from calib import fileio
from calib.errors import InputError


class OutputError(InputError):
    """An output path that must not be written (an input, a device, a link, a read-only file)."""


def check_output_path(out: str | Path, inputs: tuple[str | Path | None, ...] | list = ()) -> Path:
    """The path an output may be written to.

    Refused: a folder, a FIFO, a device or a socket (write_atomic would replace the node by a regular
    file), a symbolic link (the rename would replace the link, not the file it points to), an existing
    file without write permission bits (checked on the mode, so root is refused too), a missing folder,
    and any of `inputs` (same file by inode, or the same resolved path): the input would be lost."""
    path = Path(out)
    if path.is_symlink():
        raise OutputError(f"{path}: is a symbolic link (to {os.readlink(path)}); give the file itself as the "
                          "output, the link would be replaced")
    try:
        st = path.stat()
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputError(f"{path}: cannot be written: {exc.strerror or exc}") from None
    if st is not None:
        kind = node_kind(st.st_mode)
        if kind == "folder":
            raise OutputError(f"{path}: is a folder; give a file name to write")
        if kind:
            raise OutputError(f"{path}: is a {kind}, not a regular file: refusing to replace it")
        if not st.st_mode & 0o222:
            raise OutputError(f"{path}: is read-only (mode {st.st_mode & 0o777:o}): refusing to replace it")
    if not path.parent.is_dir():
        raise OutputError(f"{path}: folder {path.parent} does not exist")
    for src in inputs:
        if src is not None and _same_file(path, st, Path(src)):
            raise OutputError(f"{path}: is also an input ({src}); write the output to another file")
    return path


def node_kind(mode: int) -> str:
    """'' for a regular file, else what the node is."""
    for test, kind in ((stat.S_ISDIR, "folder"), (stat.S_ISFIFO, "FIFO (named pipe)"),
                       (stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device"),
                       (stat.S_ISSOCK, "socket")):
        if test(mode):
            return kind
    return ""


def _same_file(path: Path, st: os.stat_result | None, src: Path) -> bool:
    try:
        s = src.stat()
    except OSError:
        return False
    if st is not None and (st.st_dev, st.st_ino) == (s.st_dev, s.st_ino):
        return True
    try:
        return path.resolve() == src.resolve()
    except OSError:
        return False


def write_checked(path: str | Path, text: str) -> None:
    """Check the output path, then write it atomically (never a half-written file)."""
    fileio.write_atomic(check_output_path(path), text)
