"""`segment.mode: track`: Grounding DINO now and then, SAM2's video model in between.

One `Tracker` follows one camera of one episode, frame by frame in order (so a work item is a
whole episode: the state cannot cross workers). The detector runs on a frame when

- it is the episode's first frame,
- `segment.redetect_every` frames have passed since the last detection, or
- the frame before it kept less than `REDETECT_AREA_FRACTION` of the tracked masks' area at
  the last detection (objects left the view, were occluded or the track drifted away).

A detection starts a new track: each box is an object, prompted on that frame, and
`Sam2Video` carries the objects' masks to the following frames. No box means no track: the
frames until the next detection get no mask and no detection, as frame mode gives a frame
where nothing is found. The rows are the frame mode's layout (`MaskRows`): on a detection
frame the detector's boxes, scores and labels; on a tracked frame each object still visible
(a non-empty mask, logit > 0), its box the bounding box of its mask in frame pixels (xyxy,
pixel edges), its score and label those of the detection it came from. What the masks are
worth against frame mode's needs real weights; the smoke models measure layout and speed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.features.encoder import (
    MaskResult,
    MaskRows,
    PromptLike,
    SpatialSemanticEncoder,
    as_frames,
)
from pipeline.features.models.grounded_sam2 import Detections
from pipeline.features.models.sam2_video import VideoTrack
from pipeline.prompt import Prompt

REDETECT_AREA_FRACTION = 0.5  # re-detect after a frame whose masks kept less of their area


@dataclass
class TrackResult:
    """What `track` gives: the masks and detections, and where the detector ran."""

    masks: MaskResult
    detected: list[int]  # frame indices (from 0) that ran Grounding DINO


def track(encoder: SpatialSemanticEncoder, frames: np.ndarray, prompt: PromptLike) -> TrackResult:
    """Track mode over one episode's (N,H,W,3) uint8 frames, in order, with `encoder`'s
    models and `segment.*`: rows in `SpatialSemanticEncoder.masks`' layout."""
    tracker = Tracker(encoder, Prompt.parse(prompt))
    return TrackResult(tracker.feed(as_frames(frames)), list(tracker.detected))


def redetect(since: int, every: int, area: int, area_at_detection: int) -> bool:
    """Whether the next frame runs the detector, `since` frames after the last detection,
    given the area (mask pixels, summed over objects) of this frame and at the detection."""
    return since >= every or area < REDETECT_AREA_FRACTION * area_at_detection


def mask_boxes(masks: torch.Tensor) -> np.ndarray:
    """xyxy boxes (n, 4) float32 around (n, H, W) boolean masks, in pixel edges (a mask of
    one pixel at (y, x) is the box (x, y, x + 1, y + 1)); rows of empty masks are zeros."""
    n = len(masks)
    out = np.zeros((n, 4), np.float32)
    if n == 0:
        return out
    rows, cols = masks.any(dim=2), masks.any(dim=1)  # (n, H), (n, W)
    for j in range(n):
        ys, xs = torch.nonzero(rows[j]).flatten(), torch.nonzero(cols[j]).flatten()
        if len(ys):
            out[j] = (int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1)
    return out


class Tracker:
    """One camera of one episode in track mode, fed its frames in order, in any chunks."""

    def __init__(
        self,
        encoder: SpatialSemanticEncoder,
        prompt: Prompt,
        on_detect: Callable[[int], None] | None = None,
    ) -> None:
        self.encoder = encoder
        self.cfg = encoder.segment_config
        self.prompt = prompt
        self.on_detect = on_detect
        self.detected: list[int] = []  # the episode's frame indices that ran the detector
        self.frame = 0  # frames seen
        self.due = True  # the next frame runs the detector
        self.since = 0  # frames since the last detection, that one included
        self.area_at_detection = 0
        self.track: VideoTrack | None = None
        self.detection = Detections.empty()

    def feed(self, frames: np.ndarray) -> MaskResult:
        """The rows of the next (N, H, W, 3) uint8 frames of the episode."""
        rows = MaskRows(len(frames), frames.shape[1:3], self.cfg, self.prompt)
        for i, frame in enumerate(frames):
            det, logits = self._detect(frame) if self.due else self._follow(frame)
            rows.put(i, det, logits)
            self.since += 1
            area = int((logits > 0).sum())
            if self.since == 1:
                self.area_at_detection = area
            self.due = redetect(self.since, self.cfg.redetect_every, area, self.area_at_detection)
            self.frame += 1
        return rows.result()

    def _detect(self, frame: np.ndarray) -> tuple[Detections, torch.Tensor]:
        cfg = self.cfg
        det = self.encoder.detector.detect(
            frame[None], self.prompt, cfg.box_threshold, cfg.text_threshold, cfg.max_detections
        )[0]
        self.detected.append(self.frame)
        if self.on_detect is not None:
            self.on_detect(self.frame)
        self.since = 0
        self.detection = det
        if len(det) == 0:
            self.track = None
            return det, self._none(frame)
        self.track, logits = self.encoder.video_segmenter.start(frame, det.boxes)
        return det, logits

    def _follow(self, frame: np.ndarray) -> tuple[Detections, torch.Tensor]:
        if self.track is None:  # nothing was found at the last detection
            return Detections.empty(), self._none(frame)
        logits = self.encoder.video_segmenter.step(self.track, frame)
        visible = (logits > 0).flatten(1).any(dim=1).cpu()
        keep = torch.nonzero(visible).flatten()
        d = self.detection
        idx = keep.numpy()
        det = Detections(
            mask_boxes((logits[keep] > 0).cpu()),
            d.scores[idx],
            d.labels[idx],
            [d.phrases[j] for j in idx.tolist()],
        )
        return det, logits[keep.to(logits.device)]

    def _none(self, frame: np.ndarray) -> torch.Tensor:
        return torch.zeros((0, frame.shape[0], frame.shape[1]))
