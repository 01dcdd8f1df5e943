"""The spatial-semantic observation z = z_f ⊕ z_d of S²-Diffusion, for datasets and deployment.

`SpatialSemanticEncoder` is the one object that turns RGB frames and a prompt into the mask
channel (Grounded-SAM2, fused by a pixel-wise max) and the depth channel (Depth-Anything-V2,
normalised into [0, 1]). The feature stages build datasets with it and a deployed policy calls it
on live frames, so the two cannot drift apart. Models load lazily, once, on first use.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from pipeline.config import DepthConfig, ModelsConfig, Params, SegmentConfig, to_dict
from pipeline.features.channels import normalize_depth, spatial_semantic, stored_depth, stored_mask
from pipeline.features.models.depth import DepthAnything
from pipeline.features.models.grounded_sam2 import (
    Detections,
    GroundingDino,
    Sam2,
)
from pipeline.features.models.loading import (
    ResolvedModel,
    Role,
    resolve,
    resolve_device,
    weights_sha256,
)
from pipeline.features.models.sam2_video import Sam2Video
from pipeline.prompt import Prompt

log = logging.getLogger(__name__)
PromptLike = Prompt | str | Sequence[str]  # parsed once, by `Prompt.parse`

__all__ = [
    "MaskResult",
    "MaskRows",
    "SpatialSemanticEncoder",
    "fuse_masks",
    "normalize_depth",
]

SMOKE_WARNING = (
    "SMOKE MODELS: randomly initialised models (as `s2 models tiny` writes); "
    "these masks and depth maps are NOT meaningful"
)


@dataclass
class MaskResult:
    """Masks and the detections behind them for N frames; detections padded to K.

    `mask` is z_f in [0, 1]. Rows of `boxes` (xyxy frame pixels), `scores` and `labels` (index
    into `classes`, -1 for none) beyond `counts[i]` are padding (zeros, and -1 for labels).
    """

    mask: np.ndarray  # (N, H, W) float32
    boxes: np.ndarray  # (N, K, 4) float32
    scores: np.ndarray  # (N, K) float32
    labels: np.ndarray  # (N, K) int16
    counts: np.ndarray  # (N,) int32
    classes: list[str]
    phrases: list[list[str]]
    per_class: np.ndarray | None = None  # (N, C, H, W) float32, one channel per prompt class
    box_masks: list[np.ndarray] | None = field(default=None, repr=False)  # (n_i, H, W) each

    def detections(self, i: int) -> Detections:
        n = int(self.counts[i])
        return Detections(
            self.boxes[i, :n],
            self.scores[i, :n],
            self.labels[i, :n].astype(np.int64),
            self.phrases[i],
        )

    @property
    def frames_without_detection(self) -> int:
        return int((self.counts == 0).sum())


class MaskRows:
    """A `MaskResult` filled frame by frame from detections and their masks' logits: the one
    place frame mode and track mode turn boxes and logits into the stored layout."""

    def __init__(
        self,
        n: int,
        hw: tuple[int, int],
        cfg: SegmentConfig,
        prompt: Prompt,
        keep_box_masks: bool = False,
    ) -> None:
        k = cfg.max_detections
        self.hw = (int(hw[0]), int(hw[1]))
        self.fuse_mode = cfg.fuse_mode
        self.classes = list(prompt.classes)
        self.fused = np.zeros((n, *self.hw), np.float32)
        self.per_class = (
            np.zeros((n, len(self.classes), *self.hw), np.float32) if cfg.per_class else None
        )
        self.boxes = np.zeros((n, k, 4), np.float32)
        self.scores = np.zeros((n, k), np.float32)
        self.labels = np.full((n, k), -1, np.int16)
        self.counts = np.zeros(n, np.int32)
        self.phrases: list[list[str]] = [[] for _ in range(n)]
        self.kept: list[np.ndarray] | None = [] if keep_box_masks else None

    def put(self, i: int, det: Detections, logits: torch.Tensor) -> None:
        """Frame `i`: detections `det` (at most K) and their frame-size logits (n, H, W)."""
        m = box_masks(logits, self.fuse_mode)
        self.fused[i] = fuse_masks(m, self.hw).cpu().numpy()
        if self.per_class is not None:
            lab = torch.from_numpy(det.labels).to(m.device)
            for c in range(len(self.classes)):
                self.per_class[i, c] = fuse_masks(m[lab == c], self.hw).cpu().numpy()
        if self.kept is not None:
            self.kept.append(m.cpu().numpy())
        self.counts[i] = len(det)
        self.boxes[i, : len(det)] = det.boxes
        self.scores[i, : len(det)] = det.scores
        self.labels[i, : len(det)] = det.labels
        self.phrases[i] = det.phrases

    def result(self) -> MaskResult:
        return MaskResult(
            self.fused,
            self.boxes,
            self.scores,
            self.labels,
            self.counts,
            self.classes,
            self.phrases,
            self.per_class,
            box_masks=self.kept,
        )


def box_masks(logits: torch.Tensor, mode: Literal["binary", "prob"]) -> torch.Tensor:
    """Per-box masks in [0, 1] from frame-size logits: thresholded at 0, or sigmoid."""
    return (logits > 0).float() if mode == "binary" else torch.sigmoid(logits.float())


def fuse_masks(masks: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """z_f(i,j) = max_s z_s(i,j) over per-box masks (n,H,W); all zeros when n = 0."""
    if len(masks) == 0:
        return masks.new_zeros(hw)
    return masks.max(dim=0).values


def as_frames(frames: np.ndarray) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"frames must be (N, H, W, 3) uint8 RGB, got {arr.shape} {arr.dtype}")
    return arr


class SpatialSemanticEncoder:
    """RGB frames + prompt → z (N, 2, H, W) float32 in [0, 1]: fused mask, normalised depth."""

    def __init__(
        self,
        models: ModelsConfig | None = None,
        segment: SegmentConfig | None = None,
        depth: DepthConfig | None = None,
    ) -> None:
        self.models_config = models or ModelsConfig()
        self.segment_config = segment or SegmentConfig()
        self.depth_config = depth or DepthConfig()
        self._detector: GroundingDino | None = None
        self._segmenter: Sam2 | None = None
        self._video: Sam2Video | None = None
        self._depth: DepthAnything | None = None
        self._resolved: dict[Role, ResolvedModel] = {}
        self._hashes: dict[Role, str] = {}

    @classmethod
    def from_params(cls, params: Params) -> SpatialSemanticEncoder:
        return cls(params.models, params.segment, params.depth)

    # -- models, loaded once on first use ---------------------------------------------------

    def resolved(self, role: Role) -> ResolvedModel:
        if role not in self._resolved:
            model = resolve(self.models_config, role)
            if model.smoke and not any(m.smoke for m in self._resolved.values()):
                log.warning("%s (first seen: %s at %s)", SMOKE_WARNING, role, model.path)
            self._resolved[role] = model
        return self._resolved[role]

    @property
    def detector(self) -> GroundingDino:
        if self._detector is None:
            self._detector = GroundingDino(
                self.resolved("detector"),
                resolve_device(self.segment_config.device),
                self.segment_config.detector_size,
            )
        return self._detector

    @property
    def segmenter(self) -> Sam2:
        if self._segmenter is None:
            self._segmenter = Sam2(
                self.resolved("segmenter"), resolve_device(self.segment_config.device)
            )
        return self._segmenter

    @property
    def video_segmenter(self) -> Sam2Video:
        """SAM2's video model (`segment.mode: track`), from the segmenter's own folder."""
        if self._video is None:
            self._video = Sam2Video(
                self.resolved("segmenter"), resolve_device(self.segment_config.device)
            )
        return self._video

    @property
    def depth_model(self) -> DepthAnything:
        if self._depth is None:
            self._depth = DepthAnything(
                self.resolved("depth"), resolve_device(self.depth_config.device)
            )
        return self._depth

    def smoke(self, roles: Sequence[Role] = ("detector", "segmenter", "depth")) -> bool:
        """True when any of `roles` is a tiny smoke model."""
        return any(self.resolved(r).smoke for r in roles)

    # -- features -----------------------------------------------------------------------------

    def masks(
        self, frames: np.ndarray, prompt: PromptLike, *, keep_box_masks: bool = False
    ) -> MaskResult:
        """Grounded-SAM2 on (N,H,W,3) uint8 frames, in batches of `segment.batch_size`."""
        frames = as_frames(frames)
        cfg = self.segment_config
        parsed = Prompt.parse(prompt)
        rows = MaskRows(len(frames), frames.shape[1:3], cfg, parsed, keep_box_masks)
        for start in range(0, len(frames), cfg.batch_size):
            batch = frames[start : start + cfg.batch_size]
            dets = self.detector.detect(
                batch, parsed, cfg.box_threshold, cfg.text_threshold, cfg.max_detections
            )
            logits = self.segmenter.segment(batch, [d.boxes for d in dets])
            for j, (det, lg) in enumerate(zip(dets, logits, strict=True)):
                rows.put(start + j, det, lg)
        return rows.result()

    def disparity(self, frames: np.ndarray) -> np.ndarray:
        """Raw relative disparity (N,H,W) float32 at frame size, batches of `depth.batch_size`."""
        frames = as_frames(frames)
        bs = self.depth_config.batch_size
        parts = [
            self.depth_model.predict(frames[s : s + bs]).cpu().numpy()
            for s in range(0, len(frames), bs)
        ]
        return np.concatenate(parts) if parts else np.zeros((0, *frames.shape[1:3]), np.float32)

    def depth(self, frames: np.ndarray, episode_ends: Sequence[int] | None = None) -> np.ndarray:
        """z_d (N,H,W) float32 in [0, 1], normalised as `depth.normalize` says.

        With `normalize: episode`, the frames given are one episode unless `episode_ends` says
        otherwise.
        """
        cfg = self.depth_config
        return normalize_depth(
            self.disparity(frames), cfg.normalize, cfg.low, cfg.high, episode_ends
        )

    def __call__(self, frames: np.ndarray, prompt: PromptLike) -> np.ndarray:
        """z = z_f ⊕ z_d: (N, 2, H, W) float32 in [0, 1], mask channel first."""
        frames = as_frames(frames)
        return np.stack([self.masks(frames, prompt).mask, self.depth(frames)], axis=1)

    def observation(self, frames: np.ndarray, prompt: PromptLike) -> np.ndarray:
        """z exactly as an assembled dataset holds it for these frames: (N, 2, H, W) float16,
        through the stores' quantisation (mask to 0..255, depth to float16). A deployed policy
        calls this, so it sees what it was trained on: bit for bit on the same batches and
        threads, within a float16 step otherwise (docs/DESIGN.md, "What is reproducible")."""
        frames = as_frames(frames)
        mask = stored_mask(self.masks(frames, prompt).mask)
        return spatial_semantic(mask, stored_depth(self.depth(frames)))

    # -- provenance ---------------------------------------------------------------------------

    def model_provenance(self, role: Role) -> dict[str, Any]:
        model = self.resolved(role)
        if role not in self._hashes:
            self._hashes[role] = weights_sha256(model.path)
        return {
            "id": model.id,
            "revision": model.revision,
            "weights_sha256": self._hashes[role],
            "smoke": model.smoke,
        }

    def provenance(
        self, roles: Sequence[Role] = ("detector", "segmenter", "depth")
    ) -> dict[str, Any]:
        """JSON-able facts for a store's attributes: models (id, revision, weight hash), smoke
        flag, thresholds and normalisation. Only `roles` are recorded (a depth store: depth)."""
        models = {r: self.model_provenance(r) for r in roles}
        prov: dict[str, Any] = {
            "models": models,
            "smoke_models": any(m["smoke"] for m in models.values()),
        }
        if {"detector", "segmenter"} & set(roles):
            prov["segment"] = to_dict(self.segment_config)
        if "depth" in roles:
            prov["depth"] = to_dict(self.depth_config)
        if prov["smoke_models"]:
            prov["warning"] = SMOKE_WARNING
        return prov
