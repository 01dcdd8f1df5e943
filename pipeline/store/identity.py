"""Which store is at a path: the identity a reader holds on to while it reads.

Every read is followed by a look at the identity of the store's `zarr.json`
(device, inode, mtime, size): a writer replacing the store puts a new folder in place by one
rename, so a changed identity means the frames just read may come from the replacement. The
reader then gets an error naming the replacement (its kind, producer and generation token),
never old and new frames mixed. A read that fails (a codec error, a missing shard) is reported
the same way if the store was replaced meanwhile, and as damage otherwise.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from pipeline import schema

Identity = tuple[int, int, int, int]


def identity(path: Path) -> Identity | None:
    """Which `zarr.json` is at `path` now (None: none is)."""
    try:
        st = os.stat(path / "zarr.json")
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)


def first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


def replaced_message(path: Path, was: Any) -> str:
    """The error for a store that is no longer the one opened, naming what replaced it."""
    if identity(path) is None:
        return f"{path}: was removed or replaced while being read; open it again when it is back"
    try:
        attrs = json.loads((path / "zarr.json").read_bytes()).get("attributes", {})
        producer = attrs.get(schema.ATTR_PRODUCER) or {}
        now = (
            f"a {attrs.get(schema.ATTR_SCHEMA)} store, generation "
            f"{attrs.get(schema.ATTR_GENERATION)}, written by {producer.get('name')} "
            f"{producer.get('version')}"
        )
    except (OSError, ValueError, AttributeError):
        now = "a store that cannot be read yet"
    return (
        f"{path}: was replaced while being read (it was generation {was}; now {now}); open it again"
    )
