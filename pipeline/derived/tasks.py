"""Model work over a store's frames, cut into tasks, run by an executor, written by the driver.

A task is a frozen, picklable description (the input store's path, cameras, configs) whose
`open()` loads the models once in whatever process runs it, Ray actor or this one, and returns
a function from a `WorkItem` (a frame range inside one episode) to arrays. Workers read their
own uint8 frames from the store, so only results travel back. `run_tasks` is the driver's
loop: results come back in item order and are written episode by episode by the one writer,
so no two writers ever touch a shard and memory follows one episode, not the dataset.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from tqdm import tqdm

from pipeline import schema
from pipeline.config import DepthConfig, ModelsConfig, RayConfig, SegmentConfig
from pipeline.features import (
    SpatialSemanticEncoder,
    normalize_depth,
    stored_depth,
    stored_mask,
)
from pipeline.store import Store, StoreWriter

Result = dict[str, np.ndarray]


@dataclass(frozen=True)
class WorkItem:
    """Frames [start, stop) of episode `episode` (global frame indices of the input store)."""

    episode: int
    start: int
    stop: int

    @property
    def frames(self) -> int:
        return self.stop - self.start


class Task(Protocol):
    """A picklable description of model work; `open` builds the worker where it runs.

    `batch` is the model's batch size: work items are cut at whole batches of it."""

    @property
    def batch(self) -> int: ...

    def open(self) -> Callable[[WorkItem], Result]: ...


class Executor(Protocol):
    """Runs a task over items and yields the results in item order."""

    def map(self, task: Task, items: Sequence[WorkItem]) -> Iterator[Result]: ...


def model_threads(ray: RayConfig) -> int:
    """torch threads for model work, in a Ray actor and in a local run alike:
    `ray.threads_per_actor`, else this node's cores shared among `ray.actors`."""
    if ray.threads_per_actor is not None:
        return ray.threads_per_actor
    return max(1, (os.cpu_count() or 1) // ray.actors)


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """torch on `threads` threads inside the block (None: as the caller set it), then back."""
    if threads is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class LocalExecutor:
    """Everything in this process, one item after another: tests, and small jobs without Ray.

    `threads`: torch's thread count while it runs (the stages pass `model_threads`, so a local
    run computes what a Ray actor computes); None keeps the caller's."""

    def __init__(self, threads: int | None = None) -> None:
        self.threads = threads

    def map(self, task: Task, items: Sequence[WorkItem]) -> Iterator[Result]:
        with torch_threads(self.threads):
            run = task.open()
            for item in items:
                yield run(item)


def plan_items(store: Store, frames_per_task: int, batch: int = 1) -> list[WorkItem]:
    """Each episode as one item, or several of at most `frames_per_task` frames (rounded down
    to whole batches of `batch`, one batch at least), each starting a whole number of batches
    after its episode's first frame: the same batches whatever `frames_per_task` is."""
    step = max(batch, frames_per_task // batch * batch)
    items = []
    for i in range(store.n_episodes):
        sl = store.episode_slice(i)
        for start in range(sl.start, sl.stop, step):
            items.append(WorkItem(i, start, min(sl.stop, start + step)))
    return items


def run_tasks(
    executor: Executor,
    task: Task,
    items: Sequence[WorkItem],
    writer: StoreWriter,
    *,
    finish: Callable[[Result], Result] | None = None,
    observe: Callable[[Result], None] | None = None,
    desc: str,
    progress: bool,
) -> None:
    """Write each item's results as they come, closing each episode after its last item.

    `finish`, when given, needs a whole episode (per-episode depth normalisation): the episode's
    results are then gathered, passed through it and written together. Without it, memory
    follows one work item whatever the episode's length. `observe` sees every item's results
    (e.g. to count frames without detection).
    """
    bar = tqdm(total=sum(i.frames for i in items), desc=desc, unit="frame", disable=not progress)
    parts: list[Result] = []
    try:
        for k, (item, result) in enumerate(zip(items, executor.map(task, items), strict=True)):
            last = k + 1 == len(items) or items[k + 1].episode != item.episode
            if observe is not None:
                observe(result)
            if finish is None:
                writer.write_rows(result)
            else:
                parts.append(result)
            if last:
                if finish is not None:
                    episode = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
                    writer.write_rows(finish(episode))
                    parts = []
                writer.end_episode()
            bar.update(item.frames)
    finally:
        bar.close()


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
        return {c: np.asarray(self.store.array(c)[item.start : item.stop]) for c in self.cameras}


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
    prompt: str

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
