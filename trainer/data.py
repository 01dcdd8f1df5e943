"""Training windows over a store's episodes, held in memory, normalised: what the trainer eats.

A window is `horizon` consecutive steps of one episode, as diffusion_policy's SequenceSampler
cuts them: a window may start up to `n_obs_steps - 1` steps before its episode's first frame and
end up to `n_action_steps - 1` steps after its last, the missing steps repeating the edge frame,
so every frame is once the current observation. The model sees the first `n_obs_steps` frames
of a window and denoises all `horizon` actions.

Observations come from one store: the assembled dataset's `<camera>_spatial_semantic` channels
for `[mask, depth]`, `[mask]`, `[depth]`, the imported store's camera for `[rgb]` (no features
needed). Episodes are read whole (one contiguous read per array) into memory when they fit; a
batch is then a handful of numpy gathers. When they do not, images are read per window, one
contiguous slice each, never one call per frame. Actions and low-dim are normalised to [-1, 1]
with the min and max of the training episodes, aggregated from per-episode statistics
(`pipeline.stats`): the dataset's stored ones, or the same computed from the imported rows.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import psutil
import torch
import torch.nn.functional as F
from tqdm import tqdm

from pipeline import schema, stats
from pipeline.config import ExperimentConfig
from pipeline.errors import ConfigError, StoreError
from pipeline.store import Store

log = logging.getLogger(__name__)

MEMORY_FRACTION = 0.5  # images are held in memory when they take at most this much of what's free
RANGE_EPS = 1e-6  # a dimension whose min and max are closer than this is constant


# -- windows --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Windows:
    """Window `i` covers frames start[i] .. start[i] + length - 1, clipped to its episode's
    first[i] .. last[i] (edge frames repeated); indices into the loaded arrays."""

    start: np.ndarray
    first: np.ndarray
    last: np.ndarray

    def __len__(self) -> int:
        return len(self.start)

    def frames(self, rows: np.ndarray, length: int) -> np.ndarray:
        """(len(rows), length) frame indices of the first `length` steps of windows `rows`."""
        idx = self.start[rows, None] + np.arange(length)
        return np.clip(idx, self.first[rows, None], self.last[rows, None])


def min_length(horizon: int, n_obs: int, n_act: int) -> int:
    """The shortest episode that has a window."""
    return horizon - (n_obs - 1) - (n_act - 1)


def make_windows(
    episode_ends: Sequence[int] | np.ndarray, horizon: int, n_obs: int, n_act: int
) -> Windows:
    """Every window of every episode (cumulative exclusive `episode_ends`), in order."""
    pad_before, pad_after = n_obs - 1, n_act - 1
    parts: list[tuple[np.ndarray, int, int]] = []
    begin = 0
    for end in (int(e) for e in episode_ends):
        rel = np.arange(-pad_before, end - begin - horizon + pad_after + 1)
        parts.append((begin + rel, begin, end - 1))
        begin = end
    if not parts:
        empty = np.zeros(0, np.int64)
        return Windows(empty, empty, empty)
    return Windows(
        np.concatenate([p[0] for p in parts]).astype(np.int64),
        np.concatenate([np.full(len(p[0]), p[1]) for p in parts]).astype(np.int64),
        np.concatenate([np.full(len(p[0]), p[2]) for p in parts]).astype(np.int64),
    )


# -- normalisation ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Affine:
    """y = x * scale + offset per dimension: min -> -1, max -> 1; a constant dimension -> 0."""

    scale: torch.Tensor
    offset: torch.Tensor

    @classmethod
    def from_stats(cls, agg: dict[str, np.ndarray]) -> Affine:
        lo, hi, mean = agg["min"], agg["max"], agg["mean"]
        span = hi - lo
        varies = span > RANGE_EPS
        scale = np.where(varies, 2.0 / np.where(varies, span, 1.0), 1.0)
        offset = np.where(varies, -1.0 - lo * scale, -mean)
        return cls(
            torch.tensor(scale, dtype=torch.float32), torch.tensor(offset, dtype=torch.float32)
        )

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.offset) / self.scale

    def state(self) -> dict[str, torch.Tensor]:
        return {"scale": self.scale.clone(), "offset": self.offset.clone()}


@dataclass(frozen=True)
class Normalizer:
    """Actions and the concatenated low-dim vector, each mapped to [-1, 1]."""

    action: Affine
    lowdim: Affine

    def state(self) -> dict[str, Any]:
        return {"action": self.action.state(), "lowdim": self.lowdim.state()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> Normalizer:
        return cls(Affine(**state["action"]), Affine(**state["lowdim"]))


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
        block = np.asarray(self.store.array(self.image_key)[start:stop])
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
    sha = (imported.attrs.get(schema.ATTR_SOURCE) or {}).get("sha256")
    if sha != record.get("source_sha256") or not np.array_equal(
        imported.episode_ends, dataset.episode_ends
    ):
        raise StoreError(
            f"{imported.path}: is no longer the store {dataset.path} was built from; "
            "rebuild the dataset (dvc repro)"
        )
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


def fit_normalizer(source: Source, train: Episodes) -> Normalizer:
    """Min-max of the training episodes: the dataset's stored per-episode statistics, or for an
    imported store (which keeps none) the same statistics computed from the loaded rows."""
    store = source.store

    def aggregate(key: str, rows: np.ndarray) -> dict[str, np.ndarray]:
        if store.kind == "dataset":
            return stats.aggregate(store.stats(key), train.indices)
        return stats.aggregate(
            stats.stack([stats.episode_stats(r) for r in train.per_episode(rows)])
        )

    action = aggregate("action", train.action)
    if store.kind == "dataset":
        parts = [aggregate(k, train.lowdim) for k in source.lowdim]
        low = {
            s: np.concatenate([p[s] for p in parts]) if parts else np.zeros(0)
            for s in ("min", "max", "mean")
        }
    else:
        low = aggregate("", train.lowdim)
    return Normalizer(Affine.from_stats(action), Affine.from_stats(low))


# -- batches ------------------------------------------------------------------------------------


def model_images(frames: np.ndarray, rgb: bool) -> torch.Tensor:
    """Stored frames -> the model's input, (..., C, H, W) float32 in [-1, 1]: RGB uint8
    (..., H, W, 3) is moved channels-first and scaled by 1/255; spatial-semantic channels
    (float16 in [0, 1]) are taken as they are. Training, evaluation and S2Policy all use this."""
    t = torch.from_numpy(np.ascontiguousarray(frames))
    t = t.movedim(-1, -3).contiguous().float().div_(255.0) if rgb else t.float()
    return t.mul_(2.0).sub_(1.0)


@dataclass(frozen=True)
class Batch:
    images: torch.Tensor  # (B, n_obs_steps, C, H, W) float32 in [-1, 1]
    lowdim: torch.Tensor  # (B, n_obs_steps, D) normalised
    action: torch.Tensor  # (B, horizon, A) normalised


@dataclass(frozen=True)
class WindowSet:
    """Windows over loaded episodes, turned into normalised batches."""

    episodes: Episodes
    windows: Windows
    normalizer: Normalizer
    rgb: bool
    horizon: int
    n_obs_steps: int

    def __len__(self) -> int:
        return len(self.windows)

    def batch(self, rows: np.ndarray) -> Batch:
        """Windows `rows` (indices into `windows`): a few gathers, no per-frame reads."""
        obs = self.windows.frames(rows, self.n_obs_steps)
        act = self.windows.frames(rows, self.horizon)
        ep = self.episodes
        return Batch(
            model_images(ep.images.take(obs), self.rgb),
            self.normalizer.lowdim(torch.from_numpy(ep.lowdim[obs])),
            self.normalizer.action(torch.from_numpy(ep.action[act])),
        )


def window_set(
    episodes: Episodes, normalizer: Normalizer, rgb: bool, horizon: int, n_obs: int, n_act: int
) -> WindowSet:
    """Every window of `episodes` (diffusion_policy's padding), batched as the model takes it."""
    windows = make_windows(episodes.ends, horizon, n_obs, n_act)
    return WindowSet(episodes, windows, normalizer, rgb, horizon, n_obs)


# -- an experiment's data -----------------------------------------------------------------------


@dataclass(frozen=True)
class Split:
    train: list[int]
    held_out: list[int]
    rule: str  # how it was made, for the record


def split_episodes(store: Store, val_ratio: float, seed: int) -> Split:
    """By episode: the store's `train` / `valid` filter keys where it has them (one implies the
    other's complement), else a seeded shuffle holding out `val_ratio` of the episodes (at least
    one when there are two or more and `val_ratio` > 0)."""
    n = store.n_episodes
    keys = store.filter_keys()
    if "train" in keys or "valid" in keys:
        train = keys.get("train") or [i for i in range(n) if i not in set(keys["valid"])]
        held = keys.get("valid") or [i for i in range(n) if i not in set(train)]
        if both := sorted(set(train) & set(held)):
            raise StoreError(
                f"{store.path}: episode {both[0]} is in both meta/filter/train and "
                "meta/filter/valid; fix the source's filter keys"
            )
        rule = "filter keys " + "/".join(k for k in ("train", "valid") if k in keys)
    else:
        order = np.random.default_rng(seed).permutation(n)
        k = min(n - 1, max(1, round(val_ratio * n))) if val_ratio > 0 and n > 1 else 0
        held, train = sorted(int(i) for i in order[:k]), sorted(int(i) for i in order[k:])
        rule = f"seeded shuffle (seed {seed}, val_ratio {val_ratio})"
    if not train:
        raise StoreError(f"{store.path}: no training episodes ({rule})")
    return Split(sorted(train), sorted(held), rule)


@dataclass(frozen=True)
class ExperimentData:
    source: Source
    split: Split
    normalizer: Normalizer
    train: WindowSet
    held_out: WindowSet | None

    def record(self, cfg: ExperimentConfig) -> dict[str, Any]:
        """What a checkpoint keeps of the data (JSON-able): enough to rebuild the inputs."""
        store, ep = self.source.store, self.train.episodes
        attrs = store.attrs
        features = None
        if not self.source.rgb:
            features = {k: attrs.get(k) for k in ("prompt", "classes", "segment", "depth")}
            features["models"] = attrs.get(schema.ATTR_MODELS)
            features["smoke_models"] = bool(attrs.get(schema.ATTR_SMOKE))
        return {
            "obs": list(cfg.obs),
            "camera": self.source.camera,
            "lowdim": self.source.lowdim,
            "lowdim_dim": int(ep.lowdim.shape[1]),
            "action_dim": int(ep.action.shape[1]),
            "image_shape": list(image_shape(self.source)),
            "frame_hw": list(frame_hw(self.source)),
            "horizon": cfg.horizon,
            "n_obs_steps": cfg.n_obs_steps,
            "n_action_steps": cfg.n_action_steps,
            "split": {
                "train": self.split.train,
                "held_out": self.split.held_out,
                "rule": self.split.rule,
            },
            "store": store.record(),
            "variant": attrs.get("variant", cfg.variant),
            "features": features,
        }


def load_experiment(
    cfg: ExperimentConfig,
    *,
    dataset: Path | None = None,
    imported: Path | None = None,
    in_memory: bool | None = None,
    progress: bool = False,
    name: str = "NAME",
) -> ExperimentData:
    """The training and held-out windows of experiment `name`, with the normaliser fitted on
    the training episodes."""
    where = f"experiments.{name}.train"  # camera, lowdim: its training keys
    source = open_source(
        cfg.obs,
        cfg.camera,
        cfg.lowdim,
        size=cfg.image_size,
        dataset=dataset,
        imported=imported,
        where=where,
    )
    split = split_episodes(source.store, cfg.val_ratio, cfg.seed)
    shape = (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps)
    train_eps = load_episodes(source, split.train, in_memory=in_memory, progress=progress)
    normalizer = fit_normalizer(source, train_eps)
    train = window_set(train_eps, normalizer, source.rgb, *shape)
    if not len(train):
        raise StoreError(
            f"{source.store.path}: no training window: every training episode is shorter than "
            f"horizon - n_obs_steps - n_action_steps + 2 = {min_length(*shape)} frames"
        )
    held = None
    if split.held_out:
        held_eps = load_episodes(source, split.held_out, in_memory=in_memory)
        held = window_set(held_eps, normalizer, source.rgb, *shape)
    return ExperimentData(source, split, normalizer, train, held)


def load_eval_set(
    record: dict[str, Any],
    normalizer: Normalizer,
    *,
    dataset: Path | None = None,
    imported: Path | None = None,
    episodes: Sequence[int] | None = None,
    in_memory: bool | None = None,
) -> WindowSet:
    """The windows of `episodes` (default all) of a store, shaped and normalised as a
    checkpoint's training data was (`record`: `ExperimentData.record`)."""
    where = f"evaluation on {dataset or imported}"
    size = tuple(record["image_shape"][1:])
    source = open_source(
        record["obs"],
        record["camera"],
        record["lowdim"],
        size=size,
        dataset=dataset,
        imported=imported,
        where=where,
    )
    if (got := image_shape(source)) != tuple(record["image_shape"]):
        raise StoreError(
            f"{source.store.path}: frames are {got}, trained on {record['image_shape']}"
        )
    eps = load_episodes(
        source,
        range(source.store.n_episodes) if episodes is None else episodes,
        in_memory=in_memory,
    )
    dims = {"lowdim": (eps.lowdim.shape[1], record["lowdim_dim"])}
    dims["action"] = (eps.action.shape[1], record["action_dim"])
    for what, (got_dim, want) in dims.items():
        if got_dim != want:
            raise StoreError(
                f"{source.store.path}: {what} has {got_dim} dimensions; the policy was trained "
                f"on {want}"
            )
    shape = (record["horizon"], record["n_obs_steps"], record["n_action_steps"])
    return window_set(eps, normalizer, source.rgb, *shape)
