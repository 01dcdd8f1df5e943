"""A folder's files, for tests that compare a store (or a cache) with another byte for byte."""

from __future__ import annotations

import hashlib
from pathlib import Path


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under `root`, by its path relative to `root` (posix), with its bytes."""
    found = sorted(p for p in root.rglob("*") if p.is_file())
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in found}


def tree_digest(root: Path) -> str:
    """One sha256 of every file's relative path and bytes, in path order."""
    h = hashlib.sha256()
    for name, data in tree_bytes(root).items():
        h.update(name.encode() + data)
    return h.hexdigest()
