"""What a store holds, file by file: the completeness record a reader can trust.

zarr reads an absent chunk as its fill value, silently, so a store whose shard file is gone (a
copy cut short, an interrupted `dvc pull`, a disk error) would read as zeros. The writer's commit
therefore records every file of the store but the root `zarr.json` (which holds the record) with
its size and CRC-32C, in the root attribute `files`. Every reader checks at open that each file
is there with its size (one `stat` a file: a store is a handful of files), so a missing or
truncated file is refused by name before anything is read; `s2 inspect --verify` also checks
every checksum. The record also names the store's content: `content_id` is a hash of it, the same
for the same bytes, and what a derived store records of each input it was computed from.

Stores written before the record existed (no `files` attribute) are read with a warning, as
before; rebuilding them (`dvc repro -f STAGE`, or the `s2` command with --force) adds it.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import google_crc32c

from pipeline import schema
from pipeline.errors import StoreError

Manifest = dict[str, list[int | str]]  # relative path -> [bytes, crc32c as 8 hex digits]
_BLOCK = 1 << 22


def _crc32c(path: Path) -> str:
    crc = 0
    with path.open("rb") as f:
        while block := f.read(_BLOCK):
            crc = google_crc32c.extend(crc, block)
    return f"{crc:08x}"


def record(folder: Path) -> Manifest:
    """Every file under `folder` but its root zarr.json, sorted, with size and CRC-32C."""
    files: Manifest = {}
    for root, dirs, names in os.walk(folder):
        dirs.sort()
        for name in sorted(names):
            path = Path(root) / name
            rel = path.relative_to(folder).as_posix()
            if rel != "zarr.json":
                files[rel] = [path.stat().st_size, _crc32c(path)]
    return files


def content_id(files: Manifest) -> str:
    """A name for the store's bytes: the same files, sizes and checksums give the same id."""
    return hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()[:32]


def _array_of(rel: str) -> str:
    """The array a file belongs to: `data/x/c/0/0` and `data/x/zarr.json` -> `data/x`."""
    parts = rel.split("/")
    if "c" in parts:
        return "/".join(parts[: parts.index("c")])
    return "/".join(parts[:-1]) or "the root group"


def parse(store: Path, value: object) -> Manifest | None:
    """The `files` attribute, checked to be a record (None: a store written before it)."""
    if value is None:
        return None
    ok = isinstance(value, dict) and all(
        isinstance(k, str)
        and isinstance(v, list)
        and len(v) == 2
        and type(v[0]) is int  # not a bool: JSON `true` is no size
        and isinstance(v[1], str)
        for k, v in value.items()
    )
    if not ok:
        raise StoreError(
            f"{store}: attribute {schema.ATTR_FILES!r} is not a file record; the store is "
            "damaged or was edited: rebuild it"
        )
    return value  # type: ignore[return-value]


def check(store: Path, files: Manifest, *, checksums: bool = False) -> int:
    """Refuse a store missing a recorded file, or holding one of another size (or, with
    `checksums`, other bytes), naming the array and the file; return the bytes checked."""
    total = 0
    for rel, (size, crc) in files.items():
        path = store / rel
        where = f"{store}: {_array_of(rel)} lacks its file {rel}"
        try:
            got = path.stat().st_size
        except OSError:
            raise StoreError(
                f"{where} (the store is incomplete: a copy or `dvc pull` cut short?); "
                "fetch it again or rebuild it"
            ) from None
        if got != size:
            raise StoreError(
                f"{store}: {_array_of(rel)}'s file {rel} has {got} bytes, not the {size} it was "
                "written with (truncated or replaced); fetch it again or rebuild it"
            )
        if checksums and _crc32c(path) != crc:
            raise StoreError(
                f"{store}: {_array_of(rel)}'s file {rel} does not hold the bytes it was written "
                "with (CRC-32C differs); fetch it again or rebuild it"
            )
        total += size
    return total
