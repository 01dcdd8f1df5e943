"""Actions and low-dim mapped to [-1, 1] with the min and max of the training episodes,
aggregated from per-episode statistics (`pipeline.store.stats`): the dataset's stored ones, or
the same computed from an imported store's rows."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from pipeline.store import stats
from trainer.episodes import Episodes, Source

RANGE_EPS = 1e-6  # a dimension whose min and max are closer than this is constant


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
