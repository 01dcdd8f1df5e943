"""Feature statistics as LeRobot computes them (`lerobot/datasets/compute_stats.py`), so a
policy trained on an export normalises exactly as on a dataset lerobot recorded.

Per episode: numeric features over every frame; image and video features over a sample of
frames (`sample_indices`: 100 frames, more past ~500, evenly spread), each frame cut to about
150 px a side by striding (`downsample`), per channel, values scaled to [0, 1] (by 255; depth
maps, flagged `is_depth_map`, are stored as floats already and are not scaled, as lerobot's
current code does). Each holds min, max, mean, std, count and the quantiles q01 ... q99 read
from a 5000-bin histogram. The dataset's statistics aggregate the episodes': weighted means,
pooled variance, count-weighted quantiles. Values are computed in float64 (lerobot's current
code casts integer images to float32 first; older releases squared uint8 pixels in uint8).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
BINS = 5000

Stats = dict[str, np.ndarray]


def sample_indices(n: int) -> list[int]:
    """lerobot's `sample_indices`: n**0.75 frames, at least 100 (or all), at most 10,000."""
    want = max(min(100, n), min(int(n**0.75), 10_000))
    return [int(i) for i in np.round(np.linspace(0, n - 1, want)).astype(int)]


def downsample(frames: np.ndarray) -> np.ndarray:
    """(N, C, H, W) strided to about 150 px a side when a side is 300 px or more."""
    h, w = frames.shape[2:]
    if max(h, w) < 300:
        return frames
    step = int((w if w > h else h) / 150)
    return frames[:, :, ::step, ::step]


def _quantile(hist: np.ndarray, edges: np.ndarray, target: float) -> float:
    cumsum = np.cumsum(hist)
    i = int(np.searchsorted(cumsum, target))
    if i == 0:
        return float(edges[0])
    if i >= len(cumsum):
        return float(edges[-1])
    before = cumsum[i - 1]
    inside = cumsum[i] - before
    if inside == 0:
        return float(edges[i])
    return float(edges[i] + (target - before) / inside * (edges[i + 1] - edges[i]))


def vector_stats(rows: np.ndarray) -> Stats:
    """(N, D) rows -> per-column statistics of shape (D,), count (1,) = N."""
    x = rows.reshape(len(rows), -1).astype(np.float64)
    n = len(x)
    mean = x.mean(axis=0)
    out: Stats = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": mean}
    if n < 2:
        out["std"] = x.std(axis=0)
        for key in QUANTILE_KEYS:
            out[key] = mean.copy()
    else:
        out["std"] = np.sqrt(np.maximum(0.0, (x**2).mean(axis=0) - mean**2))
        qs: list[list[float]] = [[] for _ in QUANTILES]
        for d in range(x.shape[1]):
            edges = np.linspace(out["min"][d] - 1e-10, out["max"][d] + 1e-10, BINS + 1)
            hist, _ = np.histogram(x[:, d], bins=edges)
            for j, q in enumerate(QUANTILES):
                qs[j].append(_quantile(hist, edges, q * n))
        for key, values in zip(QUANTILE_KEYS, qs, strict=True):
            out[key] = np.asarray(values)
    out["count"] = np.array([n])
    return out


def numeric_stats(values: np.ndarray) -> Stats:
    """A numeric feature's episode statistics: (T,) columns keep shape (1,), (T, D) give (D,)."""
    return vector_stats(values.reshape(len(values), -1))


def image_stats(frames: np.ndarray, scale: float) -> Stats:
    """Sampled (N, C, H, W) frames -> per-channel statistics of shape (C, 1, 1), divided by
    `scale`; count is the number of frames."""
    n, c = frames.shape[:2]
    per_channel = vector_stats(frames.transpose(0, 2, 3, 1).reshape(-1, c))
    out = {k: (v / scale).reshape(c, 1, 1) for k, v in per_channel.items() if k != "count"}
    out["count"] = np.array([n])
    return out


def aggregate(episodes: Sequence[Stats]) -> Stats:
    """The dataset's statistics of one feature from its episodes' (lerobot's
    `aggregate_feature_stats`)."""
    counts = np.stack([s["count"] for s in episodes]).astype(np.float64)
    means = np.stack([s["mean"] for s in episodes])
    total = counts.sum(axis=0)
    w = counts.reshape(counts.shape + (1,) * (means.ndim - counts.ndim))
    mean = (means * w).sum(axis=0) / total
    var = ((np.stack([s["std"] for s in episodes]) ** 2 + (means - mean) ** 2) * w).sum(
        axis=0
    ) / total
    out: Stats = {
        "min": np.min(np.stack([s["min"] for s in episodes]), axis=0),
        "max": np.max(np.stack([s["max"] for s in episodes]), axis=0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": total.astype(np.int64),
    }
    for key in QUANTILE_KEYS:
        out[key] = (np.stack([s[key] for s in episodes]) * w).sum(axis=0) / total
    return out


def to_json(stats: Stats) -> dict[str, list[object]]:
    return {k: np.asarray(v).tolist() for k, v in stats.items()}
