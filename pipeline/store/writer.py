"""Writing schema-v1 zarr stores.

`StoreWriter` streams frames episode by episode into a temporary sibling of the output and
renames it into place on `commit()`, so a killed writer never leaves a store that looks complete.
Frames are buffered until a shard is full and each shard file is encoded and written once, whole,
by a background thread (zarr-python spends ~0.5 ms per chunk, which one-frame chunks cannot
afford); the bytes follow the zarr v3 `sharding_indexed` spec exactly, and every read goes
through zarr itself (`pipeline.store.reader`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import struct
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import google_crc32c
import numpy as np
import zarr

from pipeline import __version__, interrupts, schema
from pipeline.config import StorageConfig
from pipeline.errors import StoreError
from pipeline.store import codecs, manifest
from pipeline.store.digests import frames_hasher
from pipeline.store.outputs import claim_output, writing_failed
from pipeline.store.reader import Store

_EMPTY = np.uint64(2**64 - 1)
WRITERS = 2
_IOV_MAX = 1024  # os.writev takes at most this many buffers (Linux's IOV_MAX)


def encode_shard(
    rows: np.ndarray, chunk_rows: int, shard_rows: int, encode: Callable[[np.ndarray], bytes]
) -> list[bytes]:
    """Encode `rows` (at most one shard) as a zarr v3 sharding_indexed shard, index at the end:
    the file's parts in order (chunks, index, crc32c), for `os.writev` (no joined copy)."""
    n_chunks = shard_rows // chunk_rows
    index = np.full((n_chunks, 2), _EMPTY, dtype="<u8")
    parts: list[bytes] = []
    offset = 0
    for i, start in enumerate(range(0, len(rows), chunk_rows)):
        chunk = rows[start : start + chunk_rows]
        if len(chunk) < chunk_rows:  # the array's last chunk is stored at full size, padded
            pad = np.zeros((chunk_rows - len(chunk), *rows.shape[1:]), dtype=rows.dtype)
            chunk = np.concatenate([chunk, pad])
        data = encode(np.ascontiguousarray(chunk))
        parts.append(data)
        index[i] = (offset, len(data))
        offset += len(data)
    index_bytes = index.tobytes()
    parts.append(index_bytes)
    parts.append(struct.pack("<I", google_crc32c.value(index_bytes)))
    return parts


def write_parts(path: Path, parts: list[bytes]) -> None:
    """Write `parts` as one new file with os.writev, resuming after short writes."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        views = [memoryview(p) for p in parts if len(p)]
        while views:
            done = os.writev(fd, views[:_IOV_MAX])
            while views and done >= len(views[0]):
                done -= len(views[0])
                views.pop(0)
            if done:
                views[0] = views[0][done:]
    finally:
        os.close(fd)


@dataclass(frozen=True)
class _Shard:
    """One shard's rows, handed to the writing thread, which encodes and writes them."""

    key: Path
    rows: np.ndarray
    layout: schema.Layout
    encode: Callable[[np.ndarray], bytes]

    def write(self) -> None:
        parts = encode_shard(self.rows, self.layout.chunk_rows, self.layout.shard_rows, self.encode)
        self.key.parent.mkdir(parents=True, exist_ok=True)
        write_parts(self.key, parts)


class _ArrayWriter:
    """One per-frame array: buffers rows and hands full shards to the shard-writing thread."""

    def __init__(
        self,
        root: Path,
        name: str,
        row_shape: tuple[int, ...],
        dtype: np.dtype,
        sink: queue.Queue[_Shard | None],
        group: zarr.Group,
        codec: codecs.ArrayCodec,
        digest: bool = False,
    ) -> None:
        self.name = name
        self.row_shape = row_shape
        self.dtype = np.dtype(dtype).newbyteorder("<")
        self.codec = codec
        self.layout = codecs.layout(codec, row_shape, self.dtype)
        self.array = group.create_array(
            name,
            shape=(0, *row_shape),
            dtype=self.dtype,
            chunks=(self.layout.chunk_rows, *row_shape),
            shards=(self.layout.shard_rows, *row_shape),
            serializer=codec.serializer,
            compressors=codec.compressors,
            fill_value=0,
        )
        self.dir = root / name / "c"
        self.sink = sink
        self.buffer = np.empty((self.layout.shard_rows, *row_shape), dtype=self.dtype)
        self.filled = 0
        self.shards_written = 0
        self.rows = 0
        # Per-episode frame digests (`pipeline.store.digests`), of the rows as zarr returns them.
        self.hasher = frames_hasher() if digest else None
        self.digests: list[str] = []

    def append(self, rows: np.ndarray) -> None:
        if rows.shape[1:] != self.row_shape:
            raise StoreError(
                f"array {self.name}: rows of shape {rows.shape[1:]} do not match {self.row_shape}"
            )

        def copy(dest: np.ndarray, start: int, stop: int) -> None:
            dest[...] = rows[start:stop]

        self.fill(len(rows), copy)

    def fill(self, n: int, read_into: Callable[[np.ndarray, int, int], None]) -> None:
        """Add `n` rows by letting `read_into(dest, start, stop)` write rows start:stop into
        `dest`, a view of the shard buffer: a reader (h5py's read_direct) fills it in place."""
        done = 0
        while done < n:
            take = min(n - done, self.layout.shard_rows - self.filled)
            read_into(self.buffer[self.filled : self.filled + take], done, done + take)
            if self.hasher is not None:
                self.hasher.update(self.buffer[self.filled : self.filled + take])
            self.filled += take
            done += take
            if self.filled == self.layout.shard_rows:
                self._flush()
        self.rows += n

    def _flush(self) -> None:
        if self.filled == 0:
            return
        key = self.dir / str(self.shards_written) / "/".join("0" * len(self.row_shape))
        self.sink.put(_Shard(key, self.buffer[: self.filled], self.layout, self.codec.encode))
        # The full buffer now belongs to the writing thread; fill a fresh one meanwhile.
        self.buffer = np.empty_like(self.buffer)
        self.shards_written += 1
        self.filled = 0

    def end_episode(self) -> None:
        if self.hasher is not None:
            self.digests.append(self.hasher.hexdigest())
            self.hasher = frames_hasher()

    def finish(self) -> None:
        self._flush()
        self.array.resize((self.rows, *self.row_shape))


class _AutoArray:
    """A camera array under `images: auto`: its first rows (codecs.SPAN_*) are kept until the
    codec is chosen on them (`codecs.choose`); then the array is made, the rows and episode
    ends kept are replayed into it, and every later call goes to it."""

    def __init__(
        self,
        name: str,
        row_shape: tuple[int, ...],
        dtype: np.dtype,
        storage: StorageConfig,
        kind: str,
        make: Callable[[codecs.ArrayCodec], _ArrayWriter],
    ) -> None:
        self.name, self.row_shape, self.dtype = name, row_shape, np.dtype(dtype)
        self.storage, self.kind, self.make = storage, kind, make
        row = max(1, int(np.prod(row_shape)) * self.dtype.itemsize)
        self.span = max(1, min(codecs.SPAN_FRAMES, codecs.SPAN_BYTES // row))
        self.kept = np.empty((self.span, *row_shape), dtype=self.dtype)
        self.kept_rows = 0  # rows kept so far (all rows, until the array is made)
        self.ends: list[int] = []
        self.inner: _ArrayWriter | None = None

    @property
    def rows(self) -> int:
        return self.inner.rows if self.inner is not None else self.kept_rows

    def append(self, rows: np.ndarray) -> None:
        if self.inner is not None:
            return self.inner.append(rows)
        if rows.shape[1:] != self.row_shape:
            raise StoreError(
                f"array {self.name}: rows of shape {rows.shape[1:]} do not match {self.row_shape}"
            )

        def copy(dest: np.ndarray, start: int, stop: int) -> None:
            dest[...] = rows[start:stop]

        self.fill(len(rows), copy)

    def fill(self, n: int, read_into: Callable[[np.ndarray, int, int], None]) -> None:
        if self.inner is not None:
            return self.inner.fill(n, read_into)
        take = min(n, self.span - self.kept_rows)
        read_into(self.kept[self.kept_rows : self.kept_rows + take], 0, take)
        self.kept_rows += take
        if self.kept_rows == self.span:
            self.open()
        if take < n:
            assert self.inner is not None
            self.inner.fill(n - take, lambda dest, a, b: read_into(dest, a + take, b + take))

    def end_episode(self) -> None:
        if self.inner is not None:
            return self.inner.end_episode()
        self.ends.append(self.kept_rows)
        if len(self.ends) >= codecs.SPAN_EPISODES:
            self.open()

    def open(self) -> _ArrayWriter:
        """Choose the codec on the rows kept, make the array and replay them into it."""
        if self.inner is None:
            kept = self.kept[: self.kept_rows]
            inner = self.make(codecs.choose(self.kind, self.name, kept, self.storage))
            start = 0
            for end in self.ends:
                inner.append(kept[start:end])
                inner.end_episode()
                start = end
            if start < len(kept):
                inner.append(kept[start:])
            self.inner, self.kept = inner, np.empty(0, dtype=self.dtype)
        return self.inner

    def finish(self) -> None:
        self.open().finish()

    @property
    def codec(self) -> codecs.ArrayCodec:
        return self.open().codec

    @property
    def layout(self) -> schema.Layout:
        return self.open().layout


class StoreWriter:
    """Write one store of a kind; use as a context manager and call `commit` at the end.

    The output is claimed first (`pipeline.store.outputs`: the input, --force and lock rules), so a
    writer that cannot write leaves nothing behind, not even an empty partial folder.
    """

    def __init__(
        self,
        path: str | Path,
        kind: str,
        *,
        force: bool = False,
        inputs: Sequence[str | Path] = (),
        storage: StorageConfig | None = None,
    ) -> None:
        self.storage = (
            storage or StorageConfig()
        )  # how camera frames are coded (pipeline.store.codecs)
        if kind not in schema.KINDS:
            raise ValueError(f"unknown store kind {kind!r}")
        self.path = Path(path)
        self.kind = kind
        self.arrays: dict[str, _ArrayWriter | _AutoArray] = {}
        self.episode_ends: list[int] = []
        self._meta: dict[str, np.ndarray] = {}
        self._queue: queue.Queue[_Shard | None] = queue.Queue(maxsize=2)
        self._error: BaseException | None = None
        self._cancel = False
        self._threads: list[threading.Thread] = []
        claim = None
        try:
            # Signals wait until the writer is whole (claimed, its zarr group open, its
            # threads started): zarr's calls run on its own event loop, and a signal raised
            # in the middle of one leaves that loop half-started.
            with interrupts.deferred():
                self.claim = claim = claim_output(self.path, inputs=inputs, force=force)
                self.tmp = claim.tmp
                self.group = zarr.open_group(self.tmp, mode="w-", zarr_format=3)
                # Two threads encode and write shards (Blosc releases the GIL) while the
                # caller reads.
                self._threads = [
                    threading.Thread(target=self._write_shards, daemon=True) for _ in range(WRITERS)
                ]
                for thread in self._threads:
                    thread.start()
        except BaseException as exc:
            self._cancel = True
            self._stop_writers()
            if claim is not None:
                claim.close()  # removes whatever of the partial was made, releases the lock
            if isinstance(exc, OSError):
                tmp = claim.tmp if claim is not None else None
                raise writing_failed(self.path, exc, tmp) from None
            raise

    def _write_shards(self) -> None:
        while (item := self._queue.get()) is not None:
            if self._error is not None or self._cancel:
                continue
            try:
                item.write()
            except BaseException as exc:  # surfaced by the next append or commit
                self._error = exc

    def _stop_writers(self) -> None:
        alive = [t for t in self._threads if t.is_alive()]
        for _ in alive:
            self._queue.put(None)
        for thread in alive:
            thread.join()
        self._threads = []

    def _check(self) -> None:
        interrupts.check()
        if self._error is not None:
            err = self._error
            if isinstance(err, OSError):
                raise writing_failed(self.path, err, self.tmp) from err
            raise StoreError(f"{self.path}: writing failed: {err}") from err

    def add_array(self, name: str, row_shape: Sequence[int], dtype: Any) -> None:
        """Declare a per-frame array `data/<name>` with rows of `row_shape`."""
        key = f"{schema.DATA}/{name}"
        shape, dt = tuple(row_shape), np.dtype(dtype)

        def make(codec: codecs.ArrayCodec) -> _ArrayWriter:
            # Lossless camera frames decode to the rows written: their digests are taken here.
            digest = schema.is_camera_array(self.kind, key, shape, dt) and not codec.lossy
            with self._io(), interrupts.deferred():  # a zarr call (see __init__)
                return _ArrayWriter(
                    self.tmp, key, shape, dt, self._queue, self.group, codec, digest
                )

        if codecs.is_auto(self.kind, key, shape, dt, self.storage):
            self.arrays[key] = _AutoArray(key, shape, dt, self.storage, self.kind, make)
        else:
            self.arrays[key] = make(codecs.codec_for(self.kind, key, shape, dt, self.storage))

    def append(self, name: str, rows: np.ndarray) -> None:
        """Add rows to `data/<name>` (converted to its dtype)."""
        self._check()
        self.arrays[f"{schema.DATA}/{name}"].append(rows)

    def fill(self, name: str, n: int, read_into: Callable[[np.ndarray, int, int], None]) -> None:
        """Add `n` rows to `data/<name>` read straight into the shard buffer (no extra copy)."""
        self._check()
        self.arrays[f"{schema.DATA}/{name}"].fill(n, read_into)

    def end_episode(self) -> None:
        """Close the current episode; every array must have the same number of rows."""
        self._check()
        counts = {k: a.rows for k, a in self.arrays.items()}
        if len(set(counts.values())) > 1:
            raise StoreError(f"{self.path}: arrays differ in length at episode end: {counts}")
        total = next(iter(counts.values()), 0)
        if total == (self.episode_ends[-1] if self.episode_ends else 0):
            raise StoreError(f"{self.path}: episode {len(self.episode_ends)} has no frames")
        self.episode_ends.append(total)
        for a in self.arrays.values():
            a.end_episode()
        for key, a in list(self.arrays.items()):
            if isinstance(a, _AutoArray) and a.inner is not None:
                self.arrays[key] = a.inner

    def write_rows(self, arrays: dict[str, np.ndarray]) -> None:
        """Append rows to several `data/<name>` arrays at once; an array is declared on first
        use with the rows' shape and dtype (only before the first episode ends)."""
        for name, rows in arrays.items():
            if f"{schema.DATA}/{name}" not in self.arrays:
                if self.episode_ends:
                    raise StoreError(f"{self.path}: array {name} appears after the first episode")
                self.add_array(name, rows.shape[1:], rows.dtype)
            self.append(name, rows)

    def write_episode(self, arrays: dict[str, np.ndarray]) -> None:
        """Append one whole episode: every `data/<name>` array at once, then close it."""
        self.write_rows(arrays)
        self.end_episode()

    def copy_episode_meta(self, store: Store) -> None:
        """Episode names, instructions and filter keys of `store`, whose episodes these are."""
        self.set_meta(schema.EPISODE_NAME, np.array(store.episode_names, dtype=str))
        self.set_meta(
            schema.EPISODE_INSTRUCTION,
            np.array(store.meta_strings(schema.EPISODE_INSTRUCTION), dtype=str),
        )
        for key, indices in store.filter_keys().items():
            self.set_meta(f"{schema.FILTER_PREFIX}{key}", np.asarray(indices, dtype=np.int64))

    def set_meta(self, name: str, values: np.ndarray) -> None:
        """An episode-level array under meta/ (names, instructions, filter subsets)."""
        self._meta[name] = values

    def commit(self, attrs: dict[str, Any]) -> Path:
        """Flush every shard, write meta and attributes, and rename the store into place.

        `attrs` is what `schema.provenance` builds: it must name the params and the source.
        """
        missing = [k for k in (schema.ATTR_PARAMS, schema.ATTR_SOURCE) if k not in attrs]
        if missing:
            raise ValueError(f"store attributes lack {missing}; build them with schema.provenance")
        closed = self.episode_ends[-1] if self.episode_ends else 0
        open_rows = {k: a.rows for k, a in self.arrays.items() if a.rows != closed}
        if open_rows:
            raise StoreError(f"{self.path}: rows after the last end_episode(): {open_rows}")
        interrupts.check()
        for key, a in list(self.arrays.items()):
            if isinstance(a, _AutoArray):  # a source shorter than the sample span
                self.arrays[key] = a = a.open()
            if a.hasher is not None:
                name = f"{schema.FRAMES_DIGEST_PREFIX}{key.removeprefix(schema.DATA + '/')}"
                self._meta[name] = np.array(a.digests, dtype=str)
        with self._io(), interrupts.deferred():  # zarr calls: a signal is raised after them
            self._finish(attrs)
        self.claim.commit()
        self.claim.close()
        return self.path

    def _finish(self, attrs: dict[str, Any]) -> None:
        """The last shards, meta arrays and root attributes, into the partial store."""
        for a in self.arrays.values():
            a.finish()
        self._stop_writers()
        if self._error is not None:
            self._check()
        ends = np.asarray(self.episode_ends, dtype=np.int64)
        self.group.create_array(schema.EPISODE_ENDS, data=ends, chunks=(max(1, len(ends)),))
        for name, values in self._meta.items():
            if values.dtype.kind in "US":
                arr = self.group.create_array(
                    name, shape=values.shape, dtype=str, chunks=(max(1, len(values)),)
                )
                if len(values):
                    arr[:] = values
            else:
                chunks = tuple(max(1, n) for n in values.shape) or (1,)
                self.group.create_array(name, data=values, chunks=chunks)
        full = {
            schema.ATTR_SCHEMA: self.kind,
            schema.ATTR_VERSION: schema.SCHEMA_VERSION,
            schema.ATTR_PRODUCER: {"name": "s2-pipeline", "version": __version__},
            schema.ATTR_STORAGE: {k: a.codec.record(a.layout) for k, a in self.arrays.items()},
            **attrs,
        }
        full[schema.ATTR_GENERATION] = self._generation(full)
        full[schema.ATTR_FILES] = manifest.record(self.tmp)  # last: every other file is written
        json.dumps(full)  # attributes are JSON; fail here rather than half-way through zarr
        self.group.attrs.update(full)

    @contextlib.contextmanager
    def _io(self) -> Iterator[None]:
        """An OSError of zarr's writes (a full disk, say) names this store."""
        try:
            yield
        except OSError as exc:
            raise writing_failed(self.path, exc, self.tmp) from exc

    def _generation(self, attrs: dict[str, Any]) -> str:
        """A token naming what this store holds: the same inputs, params and code give the same
        token (so a rerun stays byte-identical), a different store another. Readers name it
        when the store they read is replaced."""
        layout = {k: [a.rows, list(a.row_shape), a.dtype.str] for k, a in self.arrays.items()}
        basis = json.dumps(
            [attrs, layout, self.episode_ends, sorted(self._meta)], sort_keys=True, default=str
        )
        return hashlib.sha256(basis.encode()).hexdigest()[:16]

    def abort(self) -> None:
        """Stop the shard threads and remove the partial store (also on Ctrl-C or SIGTERM)."""
        self._cancel = True
        self._stop_writers()
        self.claim.close()

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self.claim.committed:  # an error, an interrupt, or the caller gave up
            self.abort()
        self.claim.close()
