"""Work over a store's frames, cut into items, run by an executor, written by the driver.

A task is a frozen, picklable description (the input store's path, cameras, configs) whose
`open()` loads the models once in whatever process runs it, Ray actor or this one, and returns
a function from a `WorkItem` (a frame range inside one episode) to arrays. Workers read their
own uint8 frames from the store, so only results travel back (the stages' tasks are in
`pipeline.stages.tasks`; this package knows nothing of models). `run_tasks` is the driver's
loop: results come back in item order and are written episode by episode by the one writer,
so no two writers ever touch a shard and memory follows one episode, not the dataset.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from tqdm import tqdm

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


def plan_items(store: Store, frames_per_task: int, batch: int) -> list[WorkItem]:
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
