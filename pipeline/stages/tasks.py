"""The model stages' tasks: Depth-Anything-V2 and Grounded-SAM2 over work items.

Each task is a frozen, picklable description (`pipeline.execution.Task`) that opens its
encoder once wherever it runs (a Ray actor or this process) and maps a work item's frames,
read from the imported store by the worker itself, to the arrays the stage stores.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline import schema
from pipeline.config import DepthConfig, ModelsConfig, SegmentConfig
from pipeline.execution import Result, WorkItem
from pipeline.features.channels import normalize_depth, stored_depth, stored_mask
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.prompt import Prompt
from pipeline.store import Store


class _Worker:
    """Opens the input store and the encoder once; reads frames without holding the model.

    An executor may call one worker from two threads: reading and decoding the next item's
    frames then overlaps with inference on this one, which runs one at a time (`lock`).
    """

    def __init__(self, store: str, cameras: Sequence[str], encoder: SpatialSemanticEncoder):
        self.store = Store(store, "imported")
        self.cameras = list(cameras)
        self.encoder = encoder
        self.lock = threading.Lock()

    def frames(self, item: WorkItem) -> dict[str, np.ndarray]:
        """The item's frames of each camera; a shard that does not decode is a StoreError
        naming the store, the array and the file."""
        rows = slice(item.start, item.stop)
        return {c: self.store.read_rows(c, rows) for c in self.cameras}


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

    def open(self) -> Callable[[WorkItem], Result]:
        worker = _Worker(
            self.store, self.cameras, SpatialSemanticEncoder(self.models, None, self.depth)
        )
        cfg = self.depth

        def run(item: WorkItem) -> Result:
            frames = worker.frames(item)
            out = {}
            with worker.lock:
                for cam, rgb in frames.items():
                    disparity = worker.encoder.disparity(rgb)
                    if cfg.normalize == "frame":
                        z = normalize_depth(disparity, "frame", cfg.low, cfg.high)
                        out[schema.depth_key(cam)] = stored_depth(z)
                    else:
                        out[schema.depth_key(cam)] = disparity
            return out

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

    def open(self) -> Callable[[WorkItem], Result]:
        worker = _Worker(
            self.store, self.cameras, SpatialSemanticEncoder(self.models, self.segment, None)
        )

        def run(item: WorkItem) -> Result:
            frames = worker.frames(item)
            out: Result = {}
            with worker.lock:
                for cam, rgb in frames.items():
                    res = worker.encoder.masks(rgb, self.prompt)
                    out[schema.mask_key(cam)] = stored_mask(res.mask)
                    keys = schema.detection_keys(cam)
                    out[keys["boxes"]] = res.boxes
                    out[keys["scores"]] = res.scores
                    out[keys["labels"]] = res.labels
                    out[keys["count"]] = res.counts
                    if res.per_class is not None:
                        out[schema.per_class_key(cam)] = stored_mask(res.per_class)
            return out

        return run
