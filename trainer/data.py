"""An experiment's data: its episodes split into training and held-out, normalised, cut into
windows (`trainer.episodes`, `trainer.normalize`, `trainer.windows`): what the trainer eats,
and the evaluation sets of other variants seen through the same normalisation."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import schema
from pipeline.config import ExperimentConfig
from pipeline.errors import StoreError
from pipeline.store import Store
from trainer.episodes import Source, frame_hw, image_shape, load_episodes, open_source
from trainer.normalize import Normalizer, fit_normalizer
from trainer.windows import WindowSet, min_length, window_set

log = logging.getLogger(__name__)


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
