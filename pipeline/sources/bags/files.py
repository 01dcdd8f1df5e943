"""Finding bags in paths and staging their storage files; knows files, not messages.

Kept apart from the reading of bags (`reading.py`) so that what counts as a bag (a ROS1 `.bag`
file, a ROS2 bag folder, a bare `.db3` / `.mcap` file), the episodes' natural order and the
copies rosbags needs (zstd `file` compression undone, a SQLite `-wal` merged) can be read and
tested without rosbags: this module uses only the standard library, PyYAML and zstd.
"""

from __future__ import annotations

import re
import shutil
import sqlite3
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path, PurePath
from typing import Any

import yaml
from backports import zstd

from pipeline.errors import SourceError
from pipeline.sources.filetype import refuse_special, special_kind

STORAGE_SUFFIXES = (".db3", ".mcap")


@dataclass(frozen=True)
class Bag:
    """One recording, one episode."""

    path: Path  # the .bag file, the ROS2 folder or the bare storage file
    name: str  # episode name: the file or folder name without its suffix
    ros2: bool
    storage: tuple[Path, ...]  # what rosbags opens (ROS2: .db3 / .mcap files, maybe .zstd)
    note: str | None = None  # why it is read in an unusual way

    @property
    def files(self) -> list[Path]:
        """Every file whose bytes make the bag: what the provenance hash covers."""
        if self.path.is_dir():
            return sorted(p for p in self.path.iterdir() if p.is_file())
        return [self.path]

    @property
    def format(self) -> str:
        if not self.ros2:
            return "ros1"
        kinds = {"mcap" if ".mcap" in p.name else "sqlite3" for p in self.storage}
        return "ros2 " + "+".join(sorted(kinds))


def _natural(name: str) -> list[Any]:
    """Sort key that puts episode_2 before episode_10."""
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


BAG_EXPECTED = "a ROS 1 .bag file, a ROS 2 bag folder or a .db3 / .mcap file"


def _named_as_bag(path: Path) -> bool:
    return path.name.removesuffix(".zstd").endswith((".bag", *STORAGE_SUFFIXES))


def _is_storage(path: Path) -> bool:
    """A ROS 2 storage file; one that is a FIFO, socket or device is refused, not skipped."""
    named = path.name.removesuffix(".zstd").endswith(STORAGE_SUFFIXES)
    if named:
        refuse_special(path, "a .db3 / .mcap storage file")
    return named and path.is_file()


def _stem(path: Path) -> str:
    name = path.name.removesuffix(".zstd")
    for suffix in (".bag", *STORAGE_SUFFIXES):
        name = name.removesuffix(suffix)
    return name or path.name


def find_bags(paths: Sequence[Path]) -> list[Bag]:
    """Expand bag files, ROS2 bag folders and source folders into bags in natural name order.

    A folder with metadata.yaml is one ROS2 bag; any other folder is a source folder whose
    `.bag` files, ROS2 bag folders and bare `.db3` / `.mcap` files are one episode each (a
    sub-folder without metadata.yaml but with storage files counts as one bag read directly).
    All bags are sorted together, so a shell glob gives the same order as its folder; names
    that occur in two folders get the folder's name as a prefix.
    """
    bags: list[Bag] = []
    for path in map(Path, paths):
        if not path.exists():
            raise SourceError(f"{path}: not found")
        refuse_special(path, BAG_EXPECTED)
        if path.is_dir():
            refuse_special(path / "metadata.yaml", "a ROS 2 bag's metadata.yaml file")
        if path.is_dir() and not (path / "metadata.yaml").is_file():
            found = [b for child in sorted(path.iterdir()) if (b := _as_bag(child, nested=True))]
            if not found:
                raise SourceError(
                    f"{path}: no bags in this folder (looked for .bag files, ROS 2 bag folders "
                    "with metadata.yaml, and .db3 / .mcap files)"
                )
            bags += found
        elif bag := _as_bag(path, nested=False):
            bags.append(bag)
        else:
            raise SourceError(f"{path}: not a bag; expected {BAG_EXPECTED}")
    if len({b.path.resolve() for b in bags}) < len(bags):
        raise SourceError("the same bag is given twice; pass each bag or folder once")
    counts = Counter(b.name for b in bags)  # same names from two folders: add the folder
    bags = [
        replace(b, name=f"{b.path.parent.name}/{b.name}") if counts[b.name] > 1 else b for b in bags
    ]
    return sorted(bags, key=lambda b: (_natural(b.name), str(b.path)))


def _as_bag(path: Path, *, nested: bool) -> Bag | None:
    """`path` as a bag, or None if it is not one. Something that is named as a bag or is a
    bag's metadata.yaml but is a FIFO, socket or device is refused: reading it would block or
    never end, and skipping it would import fewer episodes than the folder holds."""
    if nested and path.name.startswith("."):
        return None
    if special_kind(path) is not None:
        if _named_as_bag(path):
            refuse_special(path, BAG_EXPECTED)
        return None
    if path.is_dir():
        refuse_special(path / "metadata.yaml", "a ROS 2 bag's metadata.yaml file")
    if path.is_file():
        if path.suffix == ".bag":
            return Bag(path, _stem(path), ros2=False, storage=(path,))
        return Bag(path, _stem(path), ros2=True, storage=(path,)) if _is_storage(path) else None
    if (path / "metadata.yaml").is_file():
        storage, note = _listed_storage(path)
        return Bag(path, _stem(path), ros2=True, storage=storage, note=note)
    if nested and path.is_dir() and (files := _storage_in(path)):
        return Bag(path, _stem(path), True, files, "no metadata.yaml: read the storage files")
    return None


def _storage_in(folder: Path) -> tuple[Path, ...]:
    return tuple(
        sorted((p for p in folder.iterdir() if _is_storage(p)), key=lambda p: _natural(p.name))
    )


def _listed_storage(folder: Path) -> tuple[tuple[Path, ...], str | None]:
    """The storage files metadata.yaml lists, or those in the folder if it lists none."""
    try:
        info = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        names = [PurePath(p).name for p in info.get("relative_file_paths") or []]
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError) as exc:
        names, why = [], f"metadata.yaml unreadable ({type(exc).__name__})"
    else:
        why = "metadata.yaml lists no files"
    files = tuple(folder / n for n in names)
    for p in files:
        refuse_special(p, "a .db3 / .mcap storage file")
    if missing := [p.name for p in files if not p.is_file()]:
        raise SourceError(
            f"{folder}: metadata.yaml lists {', '.join(missing)}, which is missing; copy the "
            "whole bag folder"
        )
    if files:
        return files, None
    if files := _storage_in(folder):
        return files, f"{why}: read the storage files"
    raise SourceError(f"{folder}: a ROS 2 bag folder without .db3 or .mcap files")


# ---------------------------------------------------------------------------------------------
# Staging storage files for rosbags


class Stager:
    """Makes storage files safe for rosbags, once per import: decompressed, WAL merged.

    Plain files are read in place: rosbags opens SQLite with `immutable=1`, which is correct
    for a database without a `-wal` file on any location, read-only ones included, and
    ignores the data still in a `-wal` file; only then is a copy made and its WAL merged.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self.done: dict[Path, list[Path]] = {}

    def paths(self, bag: Bag) -> list[Path]:
        if bag.path not in self.done:
            tmp = self.root / str(len(self.done))
            self.done[bag.path] = [self._stage(p, tmp) for p in bag.storage]
        return self.done[bag.path]

    def _stage(self, path: Path, tmp: Path) -> Path:
        if path.name.endswith(".zstd"):  # rosbag2 'file' compression
            tmp.mkdir(exist_ok=True)
            dst = tmp / path.name.removesuffix(".zstd")
            try:
                with path.open("rb") as src, zstd.open(src, "rb") as z, dst.open("wb") as f:
                    shutil.copyfileobj(z, f, 1 << 20)
            except (OSError, zstd.ZstdError) as exc:
                raise SourceError(f"{path}: cannot decompress: {exc}") from exc
            return dst
        wal = path.with_name(path.name + "-wal")
        if path.suffix == ".db3" and wal.is_file() and wal.stat().st_size:
            tmp.mkdir(exist_ok=True)
            return _merge_wal(path, tmp / path.name)
        return path


def _merge_wal(path: Path, dst: Path) -> Path:
    """Copy a SQLite database with its -wal file and fold the log into the copy."""
    try:
        shutil.copyfile(path, dst)
        shutil.copyfile(path.with_name(path.name + "-wal"), dst.with_name(dst.name + "-wal"))
        con = sqlite3.connect(dst)
        try:
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            con.execute("PRAGMA journal_mode=DELETE")
        finally:
            con.close()
    except (OSError, sqlite3.Error) as exc:
        raise SourceError(f"{path}: cannot merge its write-ahead log (-wal): {exc}") from exc
    return dst
