"""The model stages' tasks: Depth-Anything-V2 and Grounded-SAM2 over work items.

Each task is a frozen, picklable description (`pipeline.execution.Task`) that opens its
encoder once wherever it runs (a Ray actor or this process) and maps a work item's frames,
read from the imported store by the worker itself or shipped to it by the driver
(`ray.frames_from`), to the arrays the stage stores.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np

from pipeline import schema
from pipeline.config import DepthConfig, ModelsConfig, SegmentConfig
from pipeline.execution import FrameReader, Frames, Result, Run, WorkItem
from pipeline.features.channels import normalize_depth, stored_depth, stored_mask
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.tracking import track
from pipeline.prompt import Prompt


class _Worker:
    """Opens the encoder once, and the input store when it first reads frames itself; reads
    frames without holding the model.

    An executor may call one worker from two threads: reading and decoding the next item's
    frames then overlaps with inference on this one, which runs one at a time (`lock`).
    """

    def __init__(self, store: str, cameras: Sequence[str], encoder: SpatialSemanticEncoder):
        self.read = FrameReader(store, cameras)
        self.encoder = encoder
        self.lock = threading.Lock()

    def frames(self, item: WorkItem, given: Frames | None) -> Frames:
        """The item's frames of each camera: `given` (shipped by the driver), else read."""
        return self.read(item) if given is None else given


def per_episode(
    item: WorkItem, frames: np.ndarray, compute: Callable[[np.ndarray], Result]
) -> Result:
    """`compute` over each episode's frames of `item` apart, the results end to end: a model
    batches from the frames it is given, so each episode keeps its own batches however many
    short episodes share the item."""
    parts = [compute(frames[rows]) for _, rows in item.pieces()]
    if len(parts) == 1:
        return parts[0]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@dataclass(frozen=True)
class DepthTask:
    """Depth-Anything-V2 disparity per camera; normalised per frame here, or left raw (float32)
    for `normalize: episode`, which the driver applies to the whole episode (`finish_depth`)."""

    store: str
    cameras: tuple[str, ...]
    models: ModelsConfig
    depth: DepthConfig

    @property
    def batch(self) -> int:
        return self.depth.batch_size

    whole_episodes = False  # frames are independent: items of `ray.frames_per_task`

    def open(self) -> Run:
        worker = _Worker(
            self.store, self.cameras, SpatialSemanticEncoder(self.models, None, self.depth)
        )
        cfg = self.depth

        def run(item: WorkItem, given: Frames | None = None) -> Result:
            frames = worker.frames(item, given)
            out = {}
            with worker.lock:
                for cam, rgb in frames.items():
                    out.update(per_episode(item, rgb, partial(depth, schema.depth_key(cam))))
            return out

        def depth(key: str, rgb: np.ndarray) -> Result:
            disparity = worker.encoder.disparity(rgb)
            if cfg.normalize == "frame":
                z = normalize_depth(disparity, "frame", cfg.low, cfg.high)
                return {key: stored_depth(z)}
            return {key: disparity}

        return run


def finish_depth(cfg: DepthConfig) -> Callable[[Result], Result] | None:
    """The driver's per-episode step for depth: per-episode normalisation, if asked for."""
    if cfg.normalize == "frame":
        return None

    def finish(episode: Result) -> Result:
        return {
            k: stored_depth(normalize_depth(v, "episode", cfg.low, cfg.high))
            for k, v in episode.items()
        }

    return finish


@dataclass(frozen=True)
class SegmentTask:
    """Grounded-SAM2 per camera: the fused mask (uint8, z_f * 255) and the detections."""

    store: str
    cameras: tuple[str, ...]
    models: ModelsConfig
    segment: SegmentConfig
    prompt: Prompt  # parsed once, in the driver

    @property
    def batch(self) -> int:
        return self.segment.batch_size

    @property
    def whole_episodes(self) -> bool:
        """Track mode follows an episode frame by frame: its state cannot cross work items."""
        return self.segment.mode == "track"

    def open(self) -> Run:
        worker = _Worker(
            self.store, self.cameras, SpatialSemanticEncoder(self.models, self.segment, None)
        )
        masks = (
            (lambda rgb: track(worker.encoder, rgb, self.prompt).masks)
            if self.whole_episodes
            else (lambda rgb: worker.encoder.masks(rgb, self.prompt))
        )

        def run(item: WorkItem, given: Frames | None = None) -> Result:
            frames = worker.frames(item, given)
            out: Result = {}
            with worker.lock:
                for cam, rgb in frames.items():
                    out.update(per_episode(item, rgb, partial(rows, cam)))
            return out

        def rows(cam: str, rgb: np.ndarray) -> Result:
            res = masks(rgb)
            keys = schema.detection_keys(cam)
            out = {
                schema.mask_key(cam): stored_mask(res.mask),
                keys["boxes"]: res.boxes,
                keys["scores"]: res.scores,
                keys["labels"]: res.labels,
                keys["count"]: res.counts,
            }
            if res.per_class is not None:
                out[schema.per_class_key(cam)] = stored_mask(res.per_class)
            return out

        return run
