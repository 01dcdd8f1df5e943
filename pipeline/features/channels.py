"""The two channels as stores keep them, in numpy alone (no torch, no models): depth normalised
into [0, 1] (per frame or per episode), masks as uint8 0..255, depth as float16, and the
dataset's observation z = z_f ⊕ z_d built from the stored channels. The encoder, the
ground-truth provider and assemble@ all quantise through here, so they cannot differ."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from pipeline import schema


def normalize_depth(
    disparity: np.ndarray,
    mode: Literal["frame", "episode"] = "frame",
    low: float = 0.02,
    high: float = 0.98,
    episode_ends: Sequence[int] | None = None,
) -> np.ndarray:
    """Robust min-max into [0, 1]: the `low`/`high` quantiles map to 0/1, the rest is clipped.

    `frame`: quantiles per frame. `episode`: per episode, the episodes given by cumulative
    exclusive `episode_ends` (none given: all of `disparity` is one episode). A constant
    frame or episode becomes zeros.
    """
    x = np.asarray(disparity, dtype=np.float32)
    if x.ndim != 3:
        raise ValueError(f"disparity must be (N, H, W), got shape {x.shape}")
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f"need 0 <= low < high <= 1, got low={low}, high={high}")
    out = np.empty_like(x)
    if mode == "frame":
        groups = [slice(i, i + 1) for i in range(len(x))]
    elif mode == "episode":
        ends = [len(x)] if episode_ends is None else [int(e) for e in episode_ends]
        steps = np.diff([0, *ends])
        if episode_ends is not None and (not ends or ends[-1] != len(x) or (steps <= 0).any()):
            raise ValueError(f"episode_ends {ends} must increase and end at {len(x)} frames")
        groups = [slice(a, b) for a, b in zip([0, *ends[:-1]], ends, strict=True)]
    else:
        raise ValueError(f"unknown depth normalisation {mode!r}")
    for g in groups:
        part = x[g]
        if part.size == 0:
            continue
        lo, hi = (np.float32(v) for v in np.quantile(part, [low, high]))
        span = hi - lo
        if not np.isfinite(span) or span <= 0:
            out[g] = 0.0
        else:
            np.clip((part - lo) / span, 0.0, 1.0, out=out[g])
    return out


def stored_mask(mask: np.ndarray) -> np.ndarray:
    """z_f in [0, 1] as mask stores keep it: uint8 0..255 (binary masks: exactly 0 and 255)."""
    scaled = np.rint(np.clip(mask, 0.0, 1.0) * schema.MASK_SCALE)
    return scaled.astype(schema.MASK_DTYPE)


def stored_depth(depth: np.ndarray) -> np.ndarray:
    """z_d in [0, 1] as depth stores keep it (float16)."""
    return np.asarray(depth).astype(schema.DEPTH_DTYPE)


def spatial_semantic(mask: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """A dataset's observation from stored channels: uint8 masks (N,H,W) and float16 depth
    (N,H,W) -> (N, 2, H, W) float16, mask first (`schema.CHANNELS`)."""
    z = np.empty((len(mask), 2, *mask.shape[1:]), schema.SPATIAL_SEMANTIC_DTYPE)
    z[:, 0] = mask / np.float32(schema.MASK_SCALE)
    z[:, 1] = depth
    return z
