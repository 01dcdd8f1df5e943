"""Where an experiment's observations come from, and its episodes held in memory.

Observations come from one store: the assembled dataset's `<camera>_spatial_semantic` channels
for `[mask, depth]`, `[mask]`, `[depth]`, the imported store's camera for `[rgb]` (no features
needed). Episodes are read whole (one contiguous read per array) into memory when they fit; a
batch is then a handful of numpy gathers. When they do not, images are read per window, one
contiguous slice each, never one call per frame.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import psutil
import torch
import torch.nn.functional as F
from tqdm import tqdm

from pipeline import schema
from pipeline.errors import ConfigError, StoreError
from pipeline.store import Store

log = logging.getLogger(__name__)

MEMORY_FRACTION = 0.5  # images are held in memory when they take at most this much of what's free


# -- where observations come from -----------------------------------------------------------


@dataclass(frozen=True)
class Source:
    """An experiment's observations in one store: an image array (with the channels taken from
    it, None for RGB), the low-dim arrays concatenated in order, and the actions."""

    store: Store
    camera: str
    image_key: str
    channels: list[int] | None
    lowdim: list[str]
    size: tuple[int, int] | None = None  # frames resized to (H, W) on reading; None: as stored

    def read(self, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) as the trainer holds them: channels taken, resized."""
        block = self.store.read_rows(self.image_key, slice(start, stop))
        if self.channels is not None:
            block = block[:, self.channels]
        return resize_frames(block, self.size, self.rgb)

    @property
    def rgb(self) -> bool:
        return self.channels is None


def imported_of(dataset: Store) -> Store:
    """The imported store a dataset was built from (its recorded input), checked to be it."""
    record = (dataset.attrs.get(schema.ATTR_INPUTS) or {}).get("imported") or {}
    found = dataset.input_path("imported")
    if found is None:
        raise StoreError(
            f"{dataset.path}: was built from the imported store {record.get('path')}, which is "
            "not here; fetch or rebuild it (dvc pull, or dvc repro)"
        )
    imported = Store(found, "imported")
    dataset.check_input("imported", imported, "rebuild the dataset (dvc repro)")
    return imported


def open_source(
    obs: Sequence[str],
    camera: str | None,
    lowdim: Sequence[str] | None,
    *,
    size: Sequence[int] | None = None,
    dataset: Path | None = None,
    imported: Path | None = None,
    where: str = "experiment",
) -> Source:
    """The store and arrays that hold `obs`: the dataset's spatial-semantic channels, or for
    `[rgb]` the imported store (given, or the one `dataset` was built from)."""
    if list(obs) == ["rgb"]:
        if imported is not None:
            store = Store(imported, "imported")
        elif dataset is not None:
            store = imported_of(Store(dataset, "dataset"))
        else:
            raise ConfigError(f"{where}: [rgb] needs an imported store")
        cameras = store.cameras()
    else:
        if dataset is None:
            raise ConfigError(f"{where}: {list(obs)} needs an assembled dataset")
        store = Store(dataset, "dataset")
        cameras = [str(c) for c in store.attrs.get(schema.ATTR_CAMERAS) or []]
    if not cameras:
        raise StoreError(f"{store.path}: has no camera to train on")
    cam = camera or cameras[0]
    if cam not in cameras:
        raise ConfigError(
            f"{where}.camera is {cam!r}, which {store.path} does not have (it has "
            f"{', '.join(cameras)})"
        )
    if store.kind == "dataset":
        have = [str(k) for k in store.attrs.get("lowdim") or []]
        key = schema.spatial_semantic_key(cam)
        channels = [list(schema.CHANNELS).index(c) for c in obs]
    else:
        have = [k for k in store.vectors() if k != "action"]  # the vectors assemble keeps
        key, channels = cam, None
    keys = list(have if lowdim is None else lowdim)
    if missing := [k for k in keys if k not in have]:
        raise ConfigError(
            f"{where}.lowdim names {missing[0]!r}, which {store.path} does not have (low-dim "
            f"arrays: {', '.join(have) or 'none'})"
        )
    hw = (int(size[0]), int(size[1])) if size is not None else None
    return Source(store, cam, key, channels, keys, hw)


# -- episodes in memory -----------------------------------------------------------------------


class Images(Protocol):
    def take(self, idx: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class MemoryImages:
    array: np.ndarray  # (T, C, H, W) float16 channels, or (T, H, W, 3) uint8 RGB

    def take(self, idx: np.ndarray) -> np.ndarray:
        return self.array[idx]


@dataclass(frozen=True)
class StoredImages:
    """Images left in the store: one contiguous read per window (a window never leaves its
    episode), `offset[j]` mapping loaded frame j to the store's frame."""

    source: Source
    offset: np.ndarray

    def take(self, idx: np.ndarray) -> np.ndarray:
        rows = []
        for row in idx:
            g = row + self.offset[row]
            lo, hi = int(g.min()), int(g.max())
            rows.append(self.source.read(lo, hi + 1)[g - lo])
        return np.stack(rows)


@dataclass(frozen=True)
class Episodes:
    """Episodes `indices` of a source, concatenated in that order."""

    indices: list[int]
    ends: np.ndarray  # cumulative exclusive, within these arrays
    images: Images
    lowdim: np.ndarray  # (T, D) float32, raw
    action: np.ndarray  # (T, A) float32, raw

    def per_episode(self, rows: np.ndarray) -> list[np.ndarray]:
        return np.split(rows, self.ends[:-1])


def image_shape(source: Source) -> tuple[int, int, int]:
    """One frame as the model sees it: (C, H, W)."""
    shape = source.store.array(source.image_key).shape
    c, hw = (3, shape[1:3]) if source.rgb else (len(source.channels or []), shape[2:4])
    h, w = source.size or (int(hw[0]), int(hw[1]))
    return (c, h, w)


def frame_hw(source: Source) -> tuple[int, int]:
    """The stored frame size (H, W), before any resizing: what a deployed camera must give."""
    shape = source.store.array(source.image_key).shape
    hw = shape[1:3] if source.rgb else shape[2:4]
    return int(hw[0]), int(hw[1])


def resize_frames(frames: np.ndarray, size: tuple[int, int] | None, rgb: bool) -> np.ndarray:
    """Frames as stored ((..., H, W, 3) uint8 RGB or (..., C, H, W) float16) at `size`, same
    layout and dtype, by area interpolation (each pixel the mean of its footprint); unchanged
    when `size` is None or already theirs. Loading and S2Policy both resize through this."""
    hw = frames.shape[-3:-1] if rgb else frames.shape[-2:]
    if size is None or tuple(hw) == tuple(size):
        return frames
    t = torch.from_numpy(np.ascontiguousarray(frames))
    lead = t.shape[:-3]
    t = t.reshape(-1, *t.shape[-3:])
    t = F.interpolate((t.permute(0, 3, 1, 2) if rgb else t).float(), size=size, mode="area")
    if rgb:
        t = t.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
    else:
        t = t.to(torch.float16)
    return t.reshape(*lead, *t.shape[1:]).numpy()


def _fits(nbytes: int) -> bool:
    return nbytes <= MEMORY_FRACTION * psutil.virtual_memory().available


def load_episodes(
    source: Source,
    indices: Sequence[int],
    *,
    in_memory: bool | None = None,
    progress: bool = False,
) -> Episodes:
    """Read episodes `indices`, one contiguous read per array and episode: low-dim and actions
    always into memory, images when they fit (`in_memory` None) or as asked."""
    store = source.store
    slices = [store.episode_slice(i) for i in indices]
    lengths = [s.stop - s.start for s in slices]
    ends = np.cumsum(lengths, dtype=np.int64)
    total = int(ends[-1]) if len(ends) else 0
    dtype = store.array(source.image_key).dtype
    c, h, w = image_shape(source)
    frame = (h, w, 3) if source.rgb else (c, h, w)
    nbytes = total * c * h * w * dtype.itemsize
    if in_memory is None and not (in_memory := _fits(nbytes)):
        log.info("%s: %.1f GiB of images: reading them per window", store.path, nbytes / 2**30)
    images = np.empty((total, *frame), dtype) if in_memory else None
    lowdim, action = [], []
    bar = tqdm(total=total, desc=f"load {store.path.name}", unit="frame", disable=not progress)
    begin = 0
    for i, sl in zip(indices, slices, strict=True):
        n = sl.stop - sl.start
        rows = store.episode(i, [*source.lowdim, "action"])
        parts = [rows[k].reshape(n, -1) for k in source.lowdim]
        lowdim.append(np.concatenate(parts, axis=1) if parts else np.zeros((n, 0)))
        action.append(rows["action"].reshape(n, -1))
        if images is not None:
            images[begin : begin + n] = source.read(sl.start, sl.stop)
        begin += n
        bar.update(n)
    bar.close()
    if images is not None:
        stored: Images = MemoryImages(images)
    else:
        starts = np.concatenate([[0], ends[:-1]])
        stored = StoredImages(source, np.repeat([s.start for s in slices] - starts, lengths))
    return Episodes(
        list(indices),
        ends,
        stored,
        np.concatenate(lowdim).astype(np.float32),
        np.concatenate(action).astype(np.float32),
    )
