"""Ground-truth features: the mask and depth channels from a simulator's own maps, no models.

A simulator can render, beside each camera image, the class of every pixel and its distance
from the camera (robosuite does on request; so does the sample scene). From those the
spatial-semantic observation needs no Grounded-SAM2 and no Depth-Anything-V2:

- mask: the pixels of the segmentation classes the prompt names, fused by a pixel-wise max
  exactly as detections are (binary, as `fuse_mode: binary`); one "detection" per prompt class
  present in a frame (its pixels' bounding box, score 1), so a ground-truth mask store has the
  same arrays as a model-built one;
- depth: disparity 1 / distance (0 where the distance is not a positive finite number), then
  the same robust normalisation into [0, 1] as the model's relative disparity (`depth.*`).

`GroundTruthEncoder` does both for a set of class names; the ground-truth stages
(`pipeline.stages.ground_truth`) and the closed-loop simulator (`trainer.sim`) both call it,
so a policy sees in closed loop exactly what its dataset held. Prompt classes are matched to
class names case-insensitively; a prompt class the segmentation does not have is an error
(a model would find nothing; ground truth knows the name is wrong).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pipeline import schema
from pipeline.config import DepthConfig, SegmentConfig
from pipeline.errors import ConfigError, StoreError
from pipeline.features.channels import normalize_depth, spatial_semantic, stored_depth, stored_mask
from pipeline.features.encoder import MaskResult, PromptLike
from pipeline.prompt import Prompt


def recorded_class_names(env_args: Any, kind: str) -> dict[int, str] | None:
    """The id -> name table of segmentation `kind` that a source's `env_args` records (under
    `schema.SEGMENTATION_CLASSES`, at its top level or in `env_kwargs`), or None."""
    if not isinstance(env_args, dict):
        return None
    for where in (env_args, env_args.get("env_kwargs")):
        if isinstance(where, dict) and isinstance(where.get(schema.SEGMENTATION_CLASSES), dict):
            table = where[schema.SEGMENTATION_CLASSES].get(kind)
            if isinstance(table, dict):
                try:
                    return {int(k): str(v) for k, v in table.items()}
                except ValueError:
                    return None
    return None


def class_ids(names: Mapping[int, str], classes: Sequence[str], where: str) -> list[list[int]]:
    """For each prompt class, the segmentation ids carrying that name (case-insensitive)."""
    by_name: dict[str, list[int]] = {}
    for i, name in sorted(names.items()):
        by_name.setdefault(name.strip().lower(), []).append(i)
    out = []
    for c in classes:
        ids = by_name.get(c.strip().lower())
        if not ids:
            have = ", ".join(dict.fromkeys(names.values()))
            raise ConfigError(
                f"{where}: the prompt names {c!r}, which the ground-truth segmentation has no "
                f"class for (its classes: {have}); name one of those, or use segment.method: "
                "models"
            )
        out.append(ids)
    return out


def as_ids(seg: np.ndarray, where: str) -> np.ndarray:
    """Segmentation maps (N, H, W) or (N, H, W, 1) as integer ids (N, H, W); a float array
    holding whole numbers (an importer that cast ids to float32) is taken back."""
    seg = np.asarray(seg)
    if seg.ndim == 4 and seg.shape[-1] == 1:
        seg = seg[..., 0]
    if seg.ndim != 3:
        raise StoreError(
            f"{where}: segmentation must be (T, H, W) or (T, H, W, 1), got {seg.shape}"
        )
    if seg.dtype.kind in "iub":
        return seg.astype(np.int64, copy=False)
    ids = np.rint(seg)
    if seg.dtype.kind != "f" or not np.array_equal(ids, seg):
        raise StoreError(f"{where}: segmentation holds {seg.dtype} values that are not class ids")
    return ids.astype(np.int64)


def as_distance(depth: np.ndarray, where: str) -> np.ndarray:
    """Depth maps (N, H, W) or (N, H, W, 1) as float32 (N, H, W)."""
    depth = np.asarray(depth)
    if depth.ndim == 4 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 3 or depth.dtype.kind not in "fiu":
        raise StoreError(
            f"{where}: depth must be numbers, (T, H, W) or (T, H, W, 1); got {depth.dtype} "
            f"{depth.shape}"
        )
    return depth.astype(np.float32, copy=False)


def disparity(distance: np.ndarray) -> np.ndarray:
    """1 / distance, 0 where the distance is not a positive finite number (no return)."""
    d = np.asarray(distance, np.float32)
    ok = np.isfinite(d) & (d > 0)
    out = np.zeros_like(d)
    np.divide(1.0, d, out=out, where=ok)
    return out


class GroundTruthEncoder:
    """Class ids + distances -> the mask and depth channels, as `SpatialSemanticEncoder` turns
    frames into them: `masks`, `depth`, `observation`. `names` maps ids to class names."""

    def __init__(
        self,
        names: Mapping[int, str],
        segment: SegmentConfig | None = None,
        depth: DepthConfig | None = None,
    ) -> None:
        self.names = dict(names)
        self.segment_config = segment or SegmentConfig(method="ground_truth")
        self.depth_config = depth or DepthConfig(method="ground_truth")

    def ids(self, prompt: PromptLike, where: str = "prompt") -> list[list[int]]:
        return class_ids(self.names, list(Prompt.parse(prompt, where).classes), where)

    def masks(self, seg: np.ndarray, prompt: PromptLike, where: str = "") -> MaskResult:
        """The prompt classes' pixels of (N, H, W) class ids, fused by max, with one box per
        class present (xyxy pixels, score 1), padded to `segment.max_detections`."""
        seg = as_ids(seg, where or "segmentation")
        classes = list(Prompt.parse(prompt, where or "prompt").classes)
        ids = class_ids(self.names, classes, where or "prompt")
        n = len(seg)
        k = self.segment_config.max_detections
        per_class: np.ndarray = np.stack([np.isin(seg, i) for i in ids], axis=1)  # (N,C,H,W)
        boxes = np.zeros((n, k, 4), np.float32)
        scores = np.zeros((n, k), np.float32)
        labels = np.full((n, k), -1, np.int16)
        counts = np.zeros(n, np.int32)
        phrases: list[list[str]] = []
        rows_any = np.any(per_class, axis=3, keepdims=False)  # (N, C, H)
        cols_any = np.any(per_class, axis=2, keepdims=False)  # (N, C, W)
        for f in range(n):
            found: list[str] = []
            for c in range(len(classes)):
                ys, xs = np.flatnonzero(rows_any[f, c]), np.flatnonzero(cols_any[f, c])
                if len(ys) and len(found) < k:
                    j = len(found)
                    boxes[f, j] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
                    scores[f, j], labels[f, j] = 1.0, c
                    found.append(classes[c])
            counts[f] = len(found)
            phrases.append(found)
        fused = np.asarray(np.any(per_class, axis=1), np.float32)
        keep = per_class.astype(np.float32) if self.segment_config.per_class else None
        return MaskResult(fused, boxes, scores, labels, counts, classes, phrases, keep)

    def depth(self, distance: np.ndarray, episode_ends: Sequence[int] | None = None) -> np.ndarray:
        """z_d (N, H, W) float32 in [0, 1] from distances, normalised as `depth.*` says."""
        cfg = self.depth_config
        d = disparity(as_distance(distance, "depth"))
        return normalize_depth(d, cfg.normalize, cfg.low, cfg.high, episode_ends)

    def observation(
        self, seg: np.ndarray, distance: np.ndarray, prompt: str | Sequence[str]
    ) -> np.ndarray:
        """z exactly as an assembled dataset holds it: (N, 2, H, W) float16, mask then depth,
        through the stores' quantisation."""
        mask = stored_mask(self.masks(seg, prompt).mask)
        return spatial_semantic(mask, stored_depth(self.depth(distance)))
