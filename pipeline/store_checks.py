"""What `Store` checks before and while it reads: structure at open, identity on every read.

At open, everything the metadata can tell is checked, so a damaged or hand-edited store is
refused with one line before any frame is read: `meta/episode_ends` is one-dimensional,
integer, strictly increasing and ends exactly where every `data/` array does; episode names and
instructions have one entry per episode; filter keys name existing episodes; the `cameras`
attribute is a list of names.

While reading, every read is followed by a look at the identity of the store's `zarr.json`
(device, inode, mtime, size): a writer replacing the store puts a new folder in place by one
rename, so a changed identity means the frames just read may come from the replacement. The
reader then gets an error naming the replacement (its kind, producer and generation token),
never old and new frames mixed. A read that fails (a codec error, a missing shard) is reported
the same way if the store was replaced meanwhile, and as damage otherwise.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from zarr.errors import ZarrUserWarning

from pipeline import schema
from pipeline.errors import StoreError

if TYPE_CHECKING:
    from pipeline.store import Store

T = TypeVar("T")
Identity = tuple[int, int, int, int]


def identity(path: Path) -> Identity | None:
    """Which `zarr.json` is at `path` now (None: none is)."""
    try:
        st = os.stat(path / "zarr.json")
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)


def _first_line(exc: BaseException) -> str:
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


def guarded(store: Store, what: str, read: Callable[[], T]) -> T:
    """Run `read` and check that the store is still the one opened; errors as StoreError.
    zarr's warnings about foreign files in the folder are not the reader's business."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ZarrUserWarning)
            value = read()
    except StoreError:
        raise
    except Exception as exc:  # zarr and the codecs raise many types for damaged data
        store.check_current()
        raise StoreError(
            f"{store.path}: cannot read {what}: the store is damaged ({_first_line(exc)}); "
            "rebuild it"
        ) from exc
    store.check_current()
    return value


def _bad(store: Store, what: str) -> StoreError:
    return StoreError(f"{store.path}: {what}; the store is damaged or was edited: rebuild it")


def check_episode_ends(store: Store, ends: np.ndarray) -> np.ndarray:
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


def validate(store: Store) -> None:
    """Everything the metadata can tell, checked before any frame is read."""
    cams = store.attrs.get(schema.ATTR_CAMERAS)
    if cams is not None and not (isinstance(cams, list) and all(isinstance(c, str) for c in cams)):
        raise _bad(
            store, f"attribute {schema.ATTR_CAMERAS!r} is {str(cams)[:60]}, not a list of names"
        )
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
