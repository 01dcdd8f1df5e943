"""Reading schema-v1 stores: `Store`, and what it checks before and while it reads.

At open, everything the metadata can tell is checked, so a damaged or hand-edited store is
refused with one line before any frame is read: every root attribute a reader uses has its
type (`schema.check_attributes`: `schema_version: true` is not version 1); the arrays the
attributes name are there (`cameras`, `lowdim`, `maps`); `meta/episode_ends` is
one-dimensional, integer, strictly increasing and ends exactly where every `data/` array does;
episode names and instructions have one entry per episode; filter keys name existing episodes;
kinds and versions it does not know are refused. Every read is guarded: a read that fails is
damage, named by store, array and file ("fetch it again or rebuild it"), or replacement when
the identity of the store's `zarr.json` changed meanwhile (`pipeline.store.identity`), never
old and new frames mixed.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import s2_zarr_codecs  # noqa: F401  (registers its codecs with zarr, entry points or not)
import zarr
from zarr.errors import ZarrUserWarning

from pipeline import schema
from pipeline.errors import StoreError
from pipeline.store import manifest
from pipeline.store.identity import first_line, identity, replaced_message
from pipeline.store.leftovers import sweep_folder

log = logging.getLogger(__name__)

T = TypeVar("T")
BLOCK_FRAMES = 1024  # frames `iter_episodes` reads at once, across short episodes


class Store:
    """A schema-v1 store opened for reading.

    Its structure is checked at open and every read checks that the store was not replaced
    meanwhile (`pipeline.store.identity`); damage and replacement are `StoreError`s.
    """

    def __init__(self, path: str | Path, kind: str | None = None) -> None:
        self.path = Path(path)
        # What killed writers left beside this store (and its neighbours), if they are gone.
        sweep_folder(self.path.parent)
        if not (self.path / "zarr.json").is_file():
            reason = "it does not exist" if not self.path.exists() else "no zarr.json"
            raise StoreError(f"{self.path}: not a zarr store ({reason})")
        self._identity = identity(self.path)
        # Opened arrays by full name: opening one reads its metadata (milliseconds through
        # zarr's event loop), which a store of 10,000 episodes read episode by episode cannot
        # pay per read. A replaced store is still seen by the identity check after each read.
        self._arrays: dict[str, zarr.Array] = {}
        try:
            self.group = zarr.open_group(self.path, mode="r")
            self.attrs: dict[str, Any] = dict(self.group.attrs)
        except Exception as exc:  # zarr raises many types for a damaged store
            raise StoreError(
                f"{self.path}: cannot open as zarr v3 ({first_line(exc)}); the "
                "store is damaged: rebuild it"
            ) from None
        if bad := schema.check_attributes(self.attrs):
            raise _bad(self, bad)
        found = self.attrs.get(schema.ATTR_SCHEMA)
        why = schema.check_kind(found, self.attrs.get(schema.ATTR_VERSION))
        if why:
            raise StoreError(f"{self.path}: cannot read a store of {why}")
        if kind is not None and found != kind:
            raise StoreError(f"{self.path}: is a {found!r} store; expected a {kind!r} store")
        self.kind: str = str(found)
        self.generation = self.attrs.get(schema.ATTR_GENERATION)
        self.files = manifest.parse(self.path, self.attrs.get(schema.ATTR_FILES))
        if self.files is None:
            log.warning(
                "%s: written before stores recorded their files: a missing file cannot be told "
                "from zeros; rebuild it to add the record",
                self.path,
            )
        else:
            manifest.check(self.path, self.files)
        if not self._has(schema.EPISODE_ENDS):
            raise StoreError(f"{self.path}: {found} store lacks {schema.EPISODE_ENDS}")
        _check_named_arrays(self)
        self.episode_ends: np.ndarray = _check_episode_ends(self, self.read(schema.EPISODE_ENDS))
        _validate(self)

    def _has(self, name: str) -> bool:
        return _guarded(self, name, lambda: name in self.group)

    def check_current(self) -> None:
        """Raise if the store at `path` is no longer the one opened (it was replaced)."""
        if identity(self.path) != self._identity:
            raise StoreError(replaced_message(self.path, self.generation))

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_frames(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    def array(self, name: str) -> zarr.Array:
        """An array by its full name (`data/action`) or its name under data/ (`action`)."""
        key = name if "/" in name else f"{schema.DATA}/{name}"
        if (known := self._arrays.get(key)) is not None:
            return known
        node = _guarded(self, f"the metadata of {key}", lambda: self.group.get(key))
        if not isinstance(node, zarr.Array):
            raise StoreError(f"{self.path}: no array {key}; it has {', '.join(self.data_keys())}")
        self._arrays[key] = node
        return node

    def read(self, name: str) -> np.ndarray:
        """The whole of a (small) array, e.g. one under meta/."""
        arr = self.array(name)
        rows = slice(0, arr.shape[0]) if arr.ndim else None
        return _guarded(self, arr.path, lambda: np.asarray(arr[...]), (arr, rows))

    def read_rows(self, name: str, rows: slice) -> np.ndarray:
        """Rows of an array, checked: a damaged chunk or a replaced store is a StoreError
        naming the array and the file."""
        arr = self.array(name)
        return _guarded(
            self,
            f"{arr.path}[{rows.start}:{rows.stop}]",
            lambda: np.asarray(arr[rows]),
            (arr, rows),
        )

    def read_at(self, name: str, indices: Sequence[int]) -> np.ndarray:
        """Rows of an array by index (a preview's frames), checked as `read_rows` is."""
        arr = self.array(name)
        if not len(indices):
            return np.zeros((0, *arr.shape[1:]), arr.dtype)

        def row(i: int) -> np.ndarray:
            return _guarded(
                self, f"{arr.path}[{i}]", lambda: np.asarray(arr[i]), (arr, slice(i, i + 1))
            )

        return np.stack([row(int(i)) for i in indices])

    def data_keys(self) -> list[str]:
        def keys() -> list[str]:
            data = self.group.get(schema.DATA)
            return sorted(data.array_keys()) if isinstance(data, zarr.Group) else []

        return _guarded(self, "the list of arrays", keys)

    def meta_strings(self, name: str) -> list[str]:
        if not self._has(name):
            return [""] * self.n_episodes
        return [str(s) for s in self.read(name)]

    @property
    def episode_names(self) -> list[str]:
        return self.meta_strings(schema.EPISODE_NAME)

    def filter_keys(self) -> dict[str, list[int]]:
        prefix = schema.FILTER_PREFIX.rstrip("/")
        node = _guarded(self, prefix, lambda: self.group.get(prefix))
        if not isinstance(node, zarr.Group):
            return {}
        out = {}
        for k in _guarded(self, prefix, lambda: sorted(node.array_keys())):
            values = self.read(f"{schema.FILTER_PREFIX}{k}")
            if values.ndim != 1 or values.dtype.kind not in "iu":
                raise StoreError(
                    f"{self.path}: {schema.FILTER_PREFIX}{k} is {values.dtype} {values.shape}; "
                    "expected episode indices: the store is damaged, rebuild it"
                )
            out[k] = [int(i) for i in values]
        return out

    def episode_slice(self, i: int) -> slice:
        start = int(self.episode_ends[i - 1]) if i > 0 else 0
        return slice(start, int(self.episode_ends[i]))

    def cameras(self) -> list[str]:
        """Camera arrays: uint8 (T, H, W, 3) under data/, in the order the store lists them."""
        listed = self.attrs.get(schema.ATTR_CAMERAS)
        keys = self.data_keys()
        found = [k for k in keys if _is_camera(self.array(k))]
        if isinstance(listed, list) and self.kind == "imported":
            return [c for c in listed if c in found] + [c for c in found if c not in listed]
        return found

    def vectors(self) -> list[str]:
        """Per-frame vectors, (T,) or (T, D) under data/: actions and proprioception, never a
        camera's frames or the per-frame maps an import may carry (a simulator's depth or
        segmentation)."""
        return [k for k in self.data_keys() if self.array(k).ndim <= 2]

    def episode(self, i: int, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """Episode `i` of each array in `keys`, one contiguous read per array."""
        self._check_episode(i)
        sl = self.episode_slice(i)
        return {k: self.read_rows(k, sl) for k in keys}

    def _check_episode(self, i: int) -> None:
        if not 0 <= i < self.n_episodes:
            raise StoreError(f"{self.path}: no episode {i}; it has {self.n_episodes}")

    def iter_episodes(
        self,
        keys: Sequence[str],
        episodes: Sequence[int] | None = None,
        *,
        block_frames: int = BLOCK_FRAMES,
    ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """(index, arrays) per episode, in order. Consecutive episodes are read together, one
        read per array for up to `block_frames` frames (an episode longer than that alone):
        each read costs milliseconds of zarr's own, which 10,000 short episodes cannot pay
        one by one. Memory follows one block, not the store."""
        order = list(range(self.n_episodes) if episodes is None else episodes)
        k = 0
        while k < len(order):
            self._check_episode(order[k])
            run = [order[k]]
            start, stop = self.episode_slice(run[0]).start, self.episode_slice(run[0]).stop
            while (
                k + len(run) < len(order)
                and order[k + len(run)] == run[-1] + 1
                and self.episode_slice(run[-1] + 1).stop - start <= block_frames
            ):
                run.append(run[-1] + 1)
                stop = self.episode_slice(run[-1]).stop
            block = {key: self.read_rows(key, slice(start, stop)) for key in keys}
            for i in run:
                sl = self.episode_slice(i)
                yield i, {key: v[sl.start - start : sl.stop - start] for key, v in block.items()}
            k += len(run)

    def frames(self, camera: str, indices: Sequence[int]) -> np.ndarray:
        """Frames of a camera array by global index, (n, H, W, 3) uint8."""
        cams = self.cameras()
        if camera not in cams:
            raise StoreError(
                f"{self.path}: no camera array {camera!r}; it has {', '.join(cams) or 'none'}"
            )
        arr = self.array(camera)
        bad = [i for i in indices if not 0 <= i < arr.shape[0]]
        if bad:
            raise StoreError(f"{self.path}: frame {bad[0]} is out of range ({arr.shape[0]} frames)")
        return self.read_at(camera, indices)

    def stats(self, array: str) -> dict[str, np.ndarray]:
        """The per-episode statistics of `array` (`pipeline.store.stats`), as stored."""
        keys = {k: schema.stats_key(array, k) for k in schema.STATS}
        missing = [v for v in keys.values() if not self._has(v)]
        if missing:
            raise StoreError(f"{self.path}: has no statistics for {array} ({missing[0]})")
        return {k: self.read(v) for k, v in keys.items()}

    def input_path(self, role: str) -> Path | None:
        """Where the input store `role` (schema.ATTR_INPUTS) is now, or None when it is not here.

        Stages record relative paths, relative to the project they ran in: that is the nearest
        ancestor of this store that holds the path (data/datasets/x.zarr -> data/imported/y.zarr),
        tried before the current folder, so a clone elsewhere or another folder's project with
        the same layout never lends its store."""
        record = (self.attrs.get(schema.ATTR_INPUTS) or {}).get(role) or {}
        if not isinstance(record, dict) or not isinstance(record.get("path"), str):
            return None
        path = Path(record["path"])
        tries = [path] if path.is_absolute() else [a / path for a in self.path.resolve().parents]
        tries += [] if path.is_absolute() else [path]
        return next((p for p in tries if (p / "zarr.json").is_file()), None)

    def record(self) -> dict[str, Any]:
        """What a derived store records of this one as its input (schema.ATTR_INPUTS)."""
        source = self.attrs.get(schema.ATTR_SOURCE) or {}
        return {
            "path": str(self.path),
            "kind": self.kind,
            "producer": self.attrs.get(schema.ATTR_PRODUCER),
            "params": self.attrs.get(schema.ATTR_PARAMS),
            "source_sha256": source.get("sha256") if isinstance(source, dict) else None,
            "content": self.content,
            **(
                {"models": self.attrs[schema.ATTR_MODELS]}
                if schema.ATTR_MODELS in self.attrs
                else {}
            ),
        }

    @property
    def content(self) -> str | None:
        """The id of this store's bytes (`manifest.content_id`); None for a store written before
        stores recorded their files."""
        return None if self.files is None else manifest.content_id(self.files)

    def check_input(self, role: str, store: Store, fix: str = "rebuild it (dvc repro)") -> None:
        """Refuse `store` as the input `role` this store was computed from unless it is that
        very store (`check_recorded`)."""
        record = (self.attrs.get(schema.ATTR_INPUTS) or {}).get(role) or {}
        what = f"{self.path}: was computed from the {role} store"
        check_recorded(record, store, what, fix, self.episode_ends)

    def iter_arrays(self) -> Iterator[tuple[str, zarr.Array]]:
        members = _guarded(
            self, "the metadata of its arrays", lambda: sorted(self.group.members(max_depth=None))
        )
        for name, node in members:
            if isinstance(node, zarr.Array):
                yield name, node

    def verify(self) -> int:
        """Check every file's checksum, then read every chunk of every array (`s2 inspect
        --verify`); return the bytes read."""
        if self.files is not None:
            manifest.check(self.path, self.files, checksums=True)
        total = 0
        for name, arr in self.iter_arrays():
            step = arr.shards[0] if arr.shards else arr.chunks[0] if arr.ndim else 1
            if arr.ndim == 0:
                self.read(name)
                continue
            for start in range(0, arr.shape[0], max(1, step)):
                rows = self.read_rows(name, slice(start, min(start + step, arr.shape[0])))
                total += rows.nbytes
        return total


def _guarded(
    store: Store,
    what: str,
    read: Callable[[], T],
    where: tuple[zarr.Array, slice | None] | None = None,
) -> T:
    """Run `read` and check that the store is still the one opened; errors as StoreError.
    `where`: the array and rows being read, so that a failure names the file at fault.
    zarr's warnings about foreign files in the folder are not the reader's business."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ZarrUserWarning)
            value = read()
    except StoreError:
        raise
    except Exception as exc:  # zarr and the codecs raise many types for damaged data
        store.check_current()
        if where is not None:
            raise _damaged_file(store, what, *where, exc) from None
        raise StoreError(
            f"{store.path}: cannot read {what}: the store is damaged ({first_line(exc)}); "
            "rebuild it"
        ) from None
    store.check_current()
    return value


def _shard_files(arr: zarr.Array, rows: slice | None) -> list[tuple[str, slice | None]]:
    """The files (relative to the store) holding `rows` of `arr`, each with its rows. Shards
    (or chunks) cover whole rows, so the file of row r is shard r // shard_rows, 0, 0, ..."""
    if rows is None or arr.ndim == 0:
        key = arr.metadata.encode_chunk_key(())
        return [(f"{arr.path}/{key}", None)]
    step = max(1, (arr.shards or arr.chunks)[0])
    out: list[tuple[str, slice | None]] = []
    for i in range(rows.start // step, max(rows.start, rows.stop - 1) // step + 1):
        key = arr.metadata.encode_chunk_key((i, *(0,) * (arr.ndim - 1)))
        span = slice(max(rows.start, i * step), min(rows.stop, (i + 1) * step))
        out.append((f"{arr.path}/{key}", span))
    return out


def _damaged_file(
    store: Store, what: str, arr: zarr.Array, rows: slice | None, exc: Exception
) -> StoreError:
    """The error of a read that failed, naming the store, the array and the file: the file
    whose checksum differs from the commit's record, else the first whose rows do not decode."""
    files = _shard_files(arr, rows)
    if store.files is not None:
        for rel, _ in files:
            if rel in store.files:
                try:
                    manifest.check(store.path, {rel: store.files[rel]}, checksums=True)
                except StoreError as damage:
                    return damage
    culprit, why = files[0][0], first_line(exc)
    for rel, span in files if len(files) > 1 else []:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ZarrUserWarning)
                np.asarray(arr[span] if span is not None else arr[...])
        except Exception as one:  # the same kinds as above
            culprit, why = rel, first_line(one)
            break
    if why.startswith("Stored and computed checksum do not match"):  # zarr's, with raw bytes
        why = "its shard index fails its CRC-32C"
    return StoreError(
        f"{store.path}: cannot read {what}: {arr.path}'s file {culprit} does not decode "
        f"({why}); the store is damaged: fetch it again or rebuild it"
    )


def _bad(store: Store, what: str) -> StoreError:
    return StoreError(f"{store.path}: {what}; the store is damaged or was edited: rebuild it")


def _check_episode_ends(store: Store, ends: np.ndarray) -> np.ndarray:
    if ends.ndim != 1 or ends.dtype.kind not in "iu":
        raise _bad(
            store, f"{schema.EPISODE_ENDS} is {ends.dtype} {ends.shape}; expected int64 (E,)"
        )
    if len(ends) and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
        first = 0 if ends[0] <= 0 else int(np.argmax(np.diff(ends) <= 0)) + 1
        raise _bad(
            store,
            f"{schema.EPISODE_ENDS} is not strictly increasing from above 0 "
            f"(episode {first} ends at {int(ends[first])})",
        )
    return ends.astype(np.int64)


def _check_named_arrays(store: Store) -> None:
    """The arrays the attributes name are there: an imported store's `cameras` (camera frames),
    `lowdim` and `maps`, a dataset's `lowdim`; each camera's array of a derived store; actions."""
    keys = set(store.data_keys())
    if schema.ACTION.removeprefix(f"{schema.DATA}/") not in keys and store.kind in (
        "imported",
        "dataset",
    ):
        raise StoreError(f"{store.path}: {store.kind} store lacks {schema.ACTION}")
    listed = [schema.ATTR_LOWDIM] + (
        [schema.ATTR_CAMERAS, schema.ATTR_MAPS] if store.kind == "imported" else []
    )
    for attr in listed:
        for name in store.attrs.get(attr) or []:
            if name not in keys:
                raise _bad(
                    store,
                    f"attribute {attr!r} names {name!r}, which is not an array under "
                    f"{schema.DATA}/ (it has {', '.join(sorted(keys)) or 'none'})",
                )
            if attr == schema.ATTR_CAMERAS and not _is_camera(store.array(name)):
                a = store.array(name)
                raise _bad(
                    store,
                    f"attribute {attr!r} names {name!r}, which is {a.dtype} {a.shape}, not "
                    "uint8 (T, H, W, 3) camera frames",
                )
    for need in schema.required_arrays(store.kind, store.attrs):
        if need != schema.ACTION and need.removeprefix(f"{schema.DATA}/") not in keys:
            raise _bad(
                store,
                f"{store.kind} store lacks {need}, the array of a camera its attribute "
                f"{schema.ATTR_CAMERAS!r} names",
            )


def _is_camera(arr: zarr.Array) -> bool:
    return arr.ndim == 4 and arr.shape[-1] == 3 and arr.dtype == np.uint8


def _validate(store: Store) -> None:
    """Everything the metadata can tell, checked before any frame is read."""
    frames, episodes = store.n_frames, store.n_episodes
    for key in store.data_keys():
        arr = store.array(key)
        if arr.ndim == 0 or arr.shape[0] != frames:
            rows = arr.shape[0] if arr.ndim else "no"
            raise _bad(
                store,
                f"data/{key} has {rows} rows but {schema.EPISODE_ENDS} ends at frame {frames}",
            )
    for name in (schema.EPISODE_NAME, schema.EPISODE_INSTRUCTION):
        if store._has(name):
            arr = store.array(name)
            if arr.shape != (episodes,):
                raise _bad(store, f"{name} has shape {arr.shape}; expected ({episodes},)")
    for key, indices in store.filter_keys().items():
        if bad := [i for i in indices if not 0 <= i < episodes]:
            raise _bad(store, f"{schema.FILTER_PREFIX}{key} names episode {bad[0]} of {episodes}")


def check_recorded(
    record: Any, store: Store, what: str, fix: str, episode_ends: np.ndarray | None = None
) -> None:
    """Refuse `store` unless it is the store `record` (a `Store.record()`) describes: the same
    content id; for stores from before content ids, the same recording (and `episode_ends`).
    The one identity rule of assemble, preview, the trainer and evaluation. `what` starts the
    message ("x.zarr: was computed from the imported store")."""
    record = record if isinstance(record, dict) else {}
    want, got = record.get("content"), store.content
    if want is not None and got is not None:
        if want != got:
            raise StoreError(
                f"{what} {record.get('path')} (content {str(want)[:12]}), not from "
                f"{store.path} (content {got[:12]}): {fix}"
            )
        return
    sha = (store.attrs.get(schema.ATTR_SOURCE) or {}).get("sha256")
    if record.get("source_sha256") != sha:
        raise StoreError(
            f"{what} of a recording with sha256 {str(record.get('source_sha256'))[:12]}, but "
            f"{store.path} holds {str(sha)[:12]}: {fix}"
        )
    if episode_ends is not None and not np.array_equal(episode_ends, store.episode_ends):
        raise StoreError(
            f"{what} {record.get('path')}, whose episodes differ from {store.path}'s: {fix}"
        )
