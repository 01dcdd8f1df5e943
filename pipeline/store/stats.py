"""Normalisation statistics kept per episode, aggregated purely.

An assembled dataset stores, for actions and each low-dim array, every episode's count, sum,
sum of squares, min and max (`meta/stats/<array>/<stat>`). Any subset of episodes (a training
split, a dataset grown by new episodes) then gets its statistics by aggregating rows, with no
pass over the frames. Sums are float64, so the mean and variance stay exact enough for
millions of frames.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline import schema


def episode_stats(rows: np.ndarray) -> dict[str, np.ndarray]:
    """One episode's statistics of (n, ...) rows, flattened per row to (D,)."""
    x = np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)
    return {
        "count": np.array(len(x), dtype=np.float64),
        "sum": x.sum(axis=0),
        "sumsq": (x * x).sum(axis=0),
        "min": x.min(axis=0),
        "max": x.max(axis=0),
    }


def stack(per_episode: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Per-episode statistics as the (E,) / (E, D) arrays the store keeps."""
    return {k: np.stack([e[k] for e in per_episode]) for k in schema.STATS}


def aggregate(
    stacked: dict[str, np.ndarray], episodes: Sequence[int] | None = None
) -> dict[str, np.ndarray]:
    """mean, std, min, max (float64, (D,)) over `episodes` (default all) from stored rows."""
    idx = slice(None) if episodes is None else np.asarray(list(episodes), dtype=np.int64)
    count = stacked["count"][idx].sum()
    if count <= 0:
        raise ValueError("no frames to aggregate statistics over")
    mean = stacked["sum"][idx].sum(axis=0) / count
    var = np.maximum(stacked["sumsq"][idx].sum(axis=0) / count - mean * mean, 0.0)
    return {
        "mean": mean,
        "std": np.sqrt(var),
        "min": stacked["min"][idx].min(axis=0),
        "max": stacked["max"][idx].max(axis=0),
        "count": np.asarray(count),
    }
