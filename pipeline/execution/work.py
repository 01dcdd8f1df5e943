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

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from tqdm import tqdm

from pipeline.store import Store, StoreWriter
from pipeline.store.cache import Entry, Hit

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


def plan_items(
    store: Store, frames_per_task: int, batch: int, episodes: Iterable[int] | None = None
) -> list[WorkItem]:
    """Each episode (of `episodes`, default all) as one item, or several of at most
    `frames_per_task` frames (rounded down to whole batches of `batch`, one batch at least),
    each starting a whole number of batches after its episode's first frame: the same batches
    whatever `frames_per_task` is, and whichever episodes are left out."""
    step = max(batch, frames_per_task // batch * batch)
    items = []
    for i in range(store.n_episodes) if episodes is None else sorted(episodes):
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
    cached: Mapping[int, Hit] | None = None,
    keep: Callable[[int], Entry] | None = None,
    finish: Callable[[Result], Result] | None = None,
    observe: Callable[[Result], None] | None = None,
    desc: str,
    progress: bool,
) -> None:
    """Write each episode in order: a `cached` one copied from its entry part by part, the
    others from their items' results as they come, each closed after its last item.

    `keep(episode)`, when given, is where a computed episode's results are kept as they are
    written (the feature cache), committed once the episode is whole, so a run killed later
    has kept every episode written before. `finish`, when given, needs a whole episode
    (per-episode depth normalisation): the episode's results are then gathered, passed
    through it and written together. Without it, memory follows one work item whatever the
    episode's length. `observe` sees every item's or cached part's results (e.g. to count
    frames without detection).
    """
    cached = cached or {}
    episodes = sorted({i.episode for i in items} | set(cached))
    total = sum(i.frames for i in items) + sum(h.frames for h in cached.values())
    bar = tqdm(total=total, desc=desc, unit="frame", disable=not progress)
    results = zip(items, executor.map(task, items), strict=True)  # lazy, in item order
    try:
        pending = next(results, None)  # the first item may fail (Ray's start): bar closed
        for episode in episodes:
            if episode in cached:
                for part in cached[episode].parts():
                    if observe is not None:
                        observe(part)
                    writer.write_rows(part)
                    bar.update(len(next(iter(part.values()))))
                writer.end_episode()
                continue
            entry = keep(episode) if keep is not None else None
            try:
                parts: list[Result] = []
                while pending is not None and pending[0].episode == episode:
                    item, result = pending
                    if observe is not None:
                        observe(result)
                    if finish is None:
                        writer.write_rows(result)
                        if entry is not None:
                            entry.add(result)
                    else:
                        parts.append(result)
                    bar.update(item.frames)
                    pending = next(results, None)
                if finish is not None:
                    whole = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
                    done = finish(whole)
                    writer.write_rows(done)
                    if entry is not None:
                        entry.add(done)
                writer.end_episode()
                if entry is not None:
                    entry.commit()
            finally:
                if entry is not None:
                    entry.discard()  # a no-op once committed
        if pending is not None:
            raise RuntimeError(f"work item {pending[0]} is of no episode being written")
    finally:
        bar.close()
