"""The per-episode feature cache on disk, and the frame digests that key it.

A model stage's result for one episode (exactly the arrays it writes for that episode) is kept
under a key naming everything that determines it (`pipeline.stages.cache` builds the key; this
module only stores and checks). An entry is two plain files, written whole and renamed into
place, so a killed writer leaves no entry, only a temporary file that the next run sweeps:

- `<key>.npz`: a zip of `.npy` members (numpy's own format, read with `allow_pickle=False`),
  `<part>/<array>.npy`, the parts in the order the stage wrote them (one per work item, so
  memory follows a work item, not the episode); integer arrays (masks, detections) deflated,
  float maps (depth) stored as they are. Fixed member dates make equal arrays equal bytes, so
  two writers of one key write the same file.
- `<key>.json`: the record: what the key was made of (for a person debugging a miss), the
  parts' arrays, dtypes and shapes, the `.npz`'s sha256, and a sha256 of the record itself.
  Written last: it commits the entry.

An entry is used only when its record checks and its `.npz` has the recorded sha256 and rows;
a damaged one is said in one line and computed again (its new result replaces it), never used.
A cache that cannot be written is said once and the stage goes on without it.

The frame digest rule is here too, once: sha256 over an episode's uint8 frames of one camera
as a reader decodes them, rows in order. The writer records it at import
(`schema.FRAMES_DIGEST_PREFIX`) for cameras stored losslessly, where decoded frames are the
frames written; for other stores it is computed from the frames (one decoding pass).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import re
import secrets
import socket
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import __version__, schema
from pipeline.errors import StoreError, os_error_message
from pipeline.store.digests import frames_digest
from pipeline.store.reader import Store

log = logging.getLogger(__name__)

FORMAT = 1  # the entry layout below; a new layout is a new folder, never a misread
_DATE = (1980, 1, 1, 0, 0, 0)  # zip's earliest date: members carry no time, bytes stay equal
_HEX64 = re.compile(r"[0-9a-f]{64}")
_DEFLATED = zipfile.ZIP_DEFLATED
Part = dict[str, np.ndarray]


def recorded_digests(store: Store, camera: str) -> list[str] | None:
    """The per-episode frame digests of `camera` the import recorded, or None where it recorded
    none (a store from before, or a camera stored lossily); damage is a StoreError."""
    name = f"{schema.FRAMES_DIGEST_PREFIX}{camera}"
    storage = (store.attrs.get(schema.ATTR_STORAGE) or {}).get(f"{schema.DATA}/{camera}") or {}
    if storage.get("lossy", True) is not False or not store._has(name):
        return None
    values = [str(v) for v in store.read(name).reshape(-1)]
    if len(values) != store.n_episodes or not all(_HEX64.fullmatch(v) for v in values):
        raise StoreError(
            f"{store.path}: {name} is not one sha256 per episode; the store is damaged or was "
            "edited: rebuild it"
        )
    return values


def episode_digests(store: Store, camera: str) -> list[str]:
    """Each episode's frame digest of `camera`: as recorded, else computed from its frames."""
    recorded = recorded_digests(store, camera)
    if recorded is not None:
        return recorded
    log.info(
        "%s: no frame digests recorded for %s (imported before they were, or stored lossily): "
        "hashing its frames",
        store.path,
        camera,
    )
    out = []
    for i in range(store.n_episodes):
        sl = store.episode_slice(i)
        step = 256
        out.append(
            frames_digest(
                store.read_rows(camera, slice(s, min(s + step, sl.stop)))
                for s in range(sl.start, sl.stop, step)
            )
        )
    return out


def key_of(parts: dict[str, Any]) -> str:
    """The key of JSON-able `parts`: the same parts, the same key, whatever the dict order."""
    text = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _record_sha256(record: dict[str, Any]) -> str:
    """The record's own checksum: of its content, whatever the spacing of its file."""
    rest = {k: v for k, v in record.items() if k != "record_sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, default=str).encode()).hexdigest()


def check_record(text: bytes, key: str, frames: int | None = None) -> dict[str, Any] | None:
    """The record of an entry of `key` (of `frames` rows, when given) in `text`, or None when
    it is not one: unparsable, its own checksum wrong, another format or key, rows that do
    not add up."""
    try:
        record = json.loads(text.decode())
        layout = record["parts"]
        rows = sum(int(p[0][2][0]) for p in layout if p)
        ok = (
            isinstance(record, dict)
            and record.get("record_sha256") == _record_sha256(record)
            and record.get("format") == FORMAT
            and record.get("key") == key
            and isinstance(layout, list)
            and rows == record.get("frames")
            and (frames is None or rows == frames)
        )
    except (ValueError, KeyError, TypeError, IndexError, AttributeError):
        ok = False
    return record if ok else None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class Hit:
    """A checked entry: its `frames` rows come back part by part (`parts`)."""

    cache: FeatureCache
    key: str
    frames: int
    layout: list[list[list[Any]]]  # per part: [name, dtype, shape] per array, in write order

    def parts(self) -> Iterator[Part]:
        """The entry's parts in order, one at a time; a change since it was checked is a
        StoreError (the zip's CRC-32 of each member, the recorded dtype and shape)."""
        path = self.cache.path(self.key, ".npz")
        try:
            with zipfile.ZipFile(path) as zf:
                for k, arrays in enumerate(self.layout):
                    part = {}
                    for name, dtype, shape in arrays:
                        raw = zf.read(f"{k}/{name}.npy")
                        arr = np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
                        if arr.dtype.str != dtype or list(arr.shape) != shape:
                            raise ValueError(f"{name} is {arr.dtype} {arr.shape}")
                        part[name] = arr
                    yield part
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            raise StoreError(
                f"{path}: the cache entry changed while this stage read it ({exc}); "
                "run the stage again"
            ) from None


class Entry:
    """One episode's result being written: `add` each part, then `commit` (or `discard`).

    Never raises for the disk: a failed write is said once and the entry is dropped."""

    def __init__(self, cache: FeatureCache, key: str, record: dict[str, Any]) -> None:
        self.cache, self.key, self.record = cache, key, record
        self.layout: list[list[list[Any]]] = []
        self.frames = 0
        self.tmp = cache.tmp_path(key)
        self.zf: zipfile.ZipFile | None = None
        self._try(self._open)

    def _open(self) -> None:
        self.zf = zipfile.ZipFile(self.tmp, "w", zipfile.ZIP_DEFLATED, allowZip64=True)

    def _try(self, step: Any, *args: Any) -> None:
        if self.cache.broken:
            self.discard()
            return
        try:
            step(*args)
        except OSError as exc:
            self.cache.fail(exc)
            self.discard()

    def add(self, part: Part) -> None:
        self._try(self._add, part)

    def _add(self, part: Part) -> None:
        if self.zf is None:
            return
        k = len(self.layout)
        arrays = []
        for name, rows in part.items():
            arr = np.ascontiguousarray(rows)
            info = zipfile.ZipInfo(f"{k}/{name}.npy", date_time=_DATE)
            # Masks, labels and counts deflate many times over; float maps barely, and
            # inflating them would cost a cached episode more than its copy.
            info.compress_type = zipfile.ZIP_STORED if arr.dtype.kind == "f" else _DEFLATED
            info._compresslevel = 1  # type: ignore[attr-defined]  # fast: a cache, not an archive
            with self.zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, arr, allow_pickle=False)
            arrays.append([name, arr.dtype.str, list(arr.shape)])
        self.layout.append(arrays)
        self.frames += len(next(iter(part.values()))) if part else 0

    def commit(self) -> None:
        """Rename the `.npz` into place, then write the record that makes it an entry."""
        self._try(self._commit)

    def _commit(self) -> None:
        if self.zf is None:
            return
        self.zf.close()
        self.zf = None
        npz, rec = self.cache.path(self.key, ".npz"), self.cache.path(self.key, ".json")
        npz.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "format": FORMAT,
            "key": self.key,
            "frames": self.frames,
            "npz_sha256": _sha256(self.tmp),
            "npz_bytes": self.tmp.stat().st_size,
            "parts": self.layout,
            "key_parts": self.record,
            "written_by": {"s2-pipeline": __version__, "host": socket.gethostname()},
        }
        record["record_sha256"] = _record_sha256(record)
        os.replace(self.tmp, npz)
        tmp = self.cache.tmp_path(self.key, ".json")
        tmp.write_text(json.dumps(record, indent=1, sort_keys=True, default=str) + "\n")
        os.replace(tmp, rec)
        self.cache.written += 1

    def discard(self) -> None:
        if self.zf is not None:
            with contextlib.suppress(Exception):
                self.zf.close()
            self.zf = None
        with contextlib.suppress(OSError):
            self.tmp.unlink()


class FeatureCache:
    """The entries of one kind of result (`depth`, `mask`) under `root`.

    `root/v<FORMAT>/<kind>/<key[:2]>/<key>.{npz,json}`; temporary files in `root/tmp`."""

    def __init__(self, root: Path, kind: str) -> None:
        self.root = Path(root)
        self.kind = kind
        self.dir = self.root / f"v{FORMAT}" / kind
        self.tmp = self.root / "tmp"
        self.broken = False  # set once a write failed: said once, then no more writes
        self.written = 0
        self.damaged = 0
        try:
            self.tmp.mkdir(parents=True, exist_ok=True)
            self._sweep()
        except OSError as exc:
            self.fail(exc)

    def fail(self, exc: OSError) -> None:
        if not self.broken:
            log.warning(
                "feature cache %s: cannot write (%s); going on without caching",
                self.root,
                os_error_message(exc),
            )
        self.broken = True

    def path(self, key: str, suffix: str) -> Path:
        return self.dir / key[:2] / f"{key}{suffix}"

    def tmp_path(self, key: str, suffix: str = ".npz") -> Path:
        host = socket.gethostname().replace("@", "_")
        return self.tmp / f"{os.getpid()}@{host}@{secrets.token_hex(4)}.{key}{suffix}"

    def _sweep(self) -> None:
        """Remove temporary files this host's dead processes left (a kill -9 mid-entry)."""
        host = socket.gethostname().replace("@", "_")
        for f in self.tmp.iterdir():
            pid, _, rest = f.name.partition("@")
            if not pid.isdigit() or not rest.startswith(f"{host}@") or _alive(int(pid)):
                continue
            with contextlib.suppress(OSError):
                f.unlink()

    def has(self, key: str) -> bool:
        """An entry's record is there (not checked: what `s2 variant list` counts)."""
        return self.path(key, ".json").is_file()

    def find(self, key: str, frames: int) -> Hit | None:
        """The entry of `key` if it is there and whole (its `.npz` has the recorded sha256 and
        `frames` rows); a damaged one is said in one line and treated as absent."""
        rec = self.path(key, ".json")
        try:
            text = rec.read_bytes()
        except (FileNotFoundError, NotADirectoryError):
            return None
        except OSError as exc:
            return self._damaged(rec, os_error_message(exc))
        record = check_record(text, key, frames)
        if record is None:
            return self._damaged(rec, "its record is not one of this key and episode")
        npz = self.path(key, ".npz")
        try:
            if _sha256(npz) != record.get("npz_sha256"):
                return self._damaged(npz, "its sha256 is not the recorded one")
        except OSError as exc:
            return self._damaged(npz, os_error_message(exc))
        return Hit(self, key, frames, record["parts"])

    def entries(self) -> list[str]:
        """The keys whose record is here (entries committed, not checked), sorted."""
        if not self.dir.is_dir():
            return []
        found = (f.stem for f in self.dir.glob("??/*.json"))
        return sorted(k for k in found if _HEX64.fullmatch(k))

    def check(self, key: str) -> str | None:
        """Why the entry of `key` here is not whole (None: its record checks and its `.npz`
        has the recorded sha256); what `s2 cache push` asks before it sends an entry."""
        try:
            record = check_record(self.path(key, ".json").read_bytes(), key)
            if record is None:
                return "its record is not one of this key"
            if _sha256(self.path(key, ".npz")) != record.get("npz_sha256"):
                return "its .npz's sha256 is not the recorded one"
        except OSError as exc:
            return os_error_message(exc)
        return None

    def adopt(self, key: str, npz: Path, rec: Path) -> str | None:
        """Make the files `npz` and `rec` (fetched from elsewhere, in `self.tmp`) the entry of
        `key`, if they check (record, then the `.npz`'s sha256): renamed into place, record
        last, as a stage commits an entry. Returns why they were refused, else None."""
        try:
            record = check_record(rec.read_bytes(), key)
            if record is None:
                return "its record is not one of this key"
            if _sha256(npz) != record.get("npz_sha256"):
                return "its .npz's sha256 is not the recorded one"
            final = self.path(key, ".npz")
            final.parent.mkdir(parents=True, exist_ok=True)
            os.replace(npz, final)
            os.replace(rec, self.path(key, ".json"))
        except OSError as exc:
            return os_error_message(exc)
        return None

    def remove(self, key: str) -> None:
        """Remove the entry of `key`: its record first, so no reader sees half an entry."""
        for suffix in (".json", ".npz"):
            with contextlib.suppress(FileNotFoundError):
                self.path(key, suffix).unlink()

    def _damaged(self, path: Path, why: str) -> Hit | None:
        log.warning("feature cache entry %s is damaged (%s): computing it again", path, why)
        self.damaged += 1
        return None

    def entry(self, key: str, record: dict[str, Any]) -> Entry:
        return Entry(self, key, record)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True
