"""Inputs that are not regular files (a FIFO, a socket, a device) are refused before any open.

Opening a FIFO for reading blocks until some process opens it for writing, a hang rather than
an error, and a character device such as /dev/zero never ends; `os.stat` tells them apart
without opening anything. One module, so both importers refuse them in the same words.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from pipeline.errors import SourceError

_KINDS = {
    stat.S_IFIFO: "a FIFO (named pipe)",
    stat.S_IFSOCK: "a socket",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
}


def special_kind(path: Path) -> str | None:
    """What `path` is (links followed) when it is neither a regular file nor a folder, in
    words; None otherwise, and when it cannot be looked at (opening it then says why)."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return None
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    return _KINDS.get(stat.S_IFMT(mode), "not a regular file")


def refuse_special(path: Path, expected: str) -> None:
    """Raise a SourceError if `path` is a FIFO, socket or device where a file is to be read."""
    kind = special_kind(path)
    if kind is not None:
        raise SourceError(
            f"{path}: is {kind}, not a regular file; expected {expected} (copy the data into "
            "a file and give that)"
        )
