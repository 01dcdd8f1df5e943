"""Work over a store's frames, cut into items, run by an executor, written by the driver.

A task is a frozen, picklable description (the input store's path, cameras, configs) whose
`open()` loads the models once in whatever process runs it, Ray actor or this one, and returns
a function from a `WorkItem` (a frame range inside one episode) to arrays. Workers read their
own uint8 frames from the store, so only results travel back, unless they cannot see the
store's path (a node without the driver's disk): then the driver reads them (`FrameReader`) and
ships them with the item (`ray.frames_from`). The stages' tasks are in `pipeline.stages.tasks`;
this package knows nothing of models. `run_tasks` is the driver's
loop: results come back in item order and are written episode by episode by the one writer,
so no two writers ever touch a shard and memory follows one episode, not the dataset.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from tqdm import tqdm

from pipeline.store import Store, StoreWriter
from pipeline.store.cache import Entry, Hit

Result = dict[str, np.ndarray]
Frames = dict[str, np.ndarray]  # camera -> uint8 (T, H, W, 3): one work item's frames


@dataclass(frozen=True)
class WorkItem:
    """Frames [start, stop) of the input store (global frame indices): part of episode
    `episode`, or whole consecutive episodes from `episode` on, `ends` being where each but
    the last ends. A task batches each episode's frames from that episode's own first frame
    (`pieces`), so packing short episodes into one item never changes a batch."""

    episode: int
    start: int
    stop: int
    ends: tuple[int, ...] = ()

    @property
    def frames(self) -> int:
        return self.stop - self.start

    def pieces(self) -> list[tuple[int, slice]]:
        """(episode, its rows within the item's frames) for each episode of the item."""
        bounds = [self.start, *self.ends, self.stop]
        return [
            (self.episode + k, slice(a - self.start, b - self.start))
            for k, (a, b) in enumerate(itertools.pairwise(bounds))
        ]


class FrameReader:
    """An item's frames of `cameras` from the store at `path`, opened on first use (a worker
    that is given its frames never opens it); a shard that does not decode is a StoreError
    naming the store, the array and the file."""

    def __init__(self, path: str, cameras: Sequence[str]) -> None:
        self.path = path
        self.cameras = list(cameras)
        self._store: Store | None = None

    def store(self) -> Store:
        if self._store is None:
            self._store = Store(self.path, "imported")
        return self._store

    def content(self) -> str | None:
        """The store's content id (what a node that reads the same store finds there)."""
        return self.store().content

    def __call__(self, item: WorkItem) -> Frames:
        rows = slice(item.start, item.stop)
        return {c: self.store().read_rows(c, rows) for c in self.cameras}


class Run(Protocol):
    """A task opened where it runs: an item's results, from the frames `given` (shipped by
    the driver), else from those it reads from the store itself."""

    def __call__(self, item: WorkItem, given: Frames | None = None) -> Result: ...


class Task(Protocol):
    """A picklable description of model work; `open` builds the worker where it runs.

    `batch` is the model's batch size: work items are cut at whole batches of it. `store` and
    `cameras` are where its frames are (`FrameReader`). `whole_episodes`: each item is a whole
    episode (a model whose state runs through one)."""

    @property
    def batch(self) -> int: ...

    @property
    def store(self) -> str: ...

    @property
    def cameras(self) -> tuple[str, ...]: ...

    @property
    def whole_episodes(self) -> bool: ...

    def open(self) -> Run: ...


class Executor(Protocol):
    """Runs a task over items and yields the results in item order."""

    def map(self, task: Task, items: Sequence[WorkItem]) -> Iterator[Result]: ...


def plan_items(
    store: Store,
    frames_per_task: int | None,
    batch: int,
    episodes: Iterable[int] | None = None,
    *,
    pack: bool = True,
) -> list[WorkItem]:
    """The work items over each episode (of `episodes`, default all), in order.

    An episode longer than `frames_per_task` frames (rounded down to whole batches of `batch`,
    one batch at least) is cut into items of at most that, each starting a whole number of
    batches after its episode's first frame: the same batches whatever `frames_per_task` is,
    and whichever episodes are left out. Shorter episodes that follow each other in the store
    are packed whole into items of up to that many frames (`pack`): an item costs a read and a
    round trip, which 10,000 short episodes cannot pay one by one; their batches stay their
    own. `pack=False` gives each episode items of its own; `frames_per_task` None, one item
    per episode, whatever its length."""
    items: list[WorkItem] = []
    packed: list[tuple[int, int, int]] = []  # (episode, start, stop) of the item being packed

    def close() -> None:
        if packed:
            first, start, _ = packed[0]
            ends = tuple(p[1] for p in packed[1:])
            items.append(WorkItem(first, start, packed[-1][2], ends))
            packed.clear()

    for i in range(store.n_episodes) if episodes is None else sorted(episodes):
        sl = store.episode_slice(i)
        if frames_per_task is None:
            if sl.stop > sl.start:
                items.append(WorkItem(i, sl.start, sl.stop))
            continue
        step = max(batch, frames_per_task // batch * batch)
        if pack and sl.stop - sl.start <= step:
            if packed and (packed[-1][0] != i - 1 or sl.stop - packed[0][1] > step):
                close()
            packed.append((i, sl.start, sl.stop))
            continue
        close()
        for start in range(sl.start, sl.stop, step):
            items.append(WorkItem(i, start, min(sl.stop, start + step)))
    close()
    return items


def _pieces(
    results: Iterator[tuple[WorkItem, Result]],
) -> Iterator[tuple[int, int, Result]]:
    """(episode, frames, rows) per episode piece of each item's result, in order."""
    for item, result in results:
        for episode, rows in item.pieces():
            yield episode, rows.stop - rows.start, {k: v[rows] for k, v in result.items()}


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
    episodes = sorted({e for i in items for e, _ in i.pieces()} | set(cached))
    total = sum(i.frames for i in items) + sum(h.frames for h in cached.values())
    bar = tqdm(total=total, desc=desc, unit="frame", disable=not progress)
    # Lazy, in item order; a packed item's result comes back split into its episodes.
    results = _pieces(zip(items, executor.map(task, items), strict=True))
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
                while pending is not None and pending[0] == episode:
                    _, frames, result = pending
                    if observe is not None:
                        observe(result)
                    if finish is None:
                        writer.write_rows(result)
                        if entry is not None:
                            entry.add(result)
                    else:
                        parts.append(result)
                    bar.update(frames)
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
            raise RuntimeError(f"a work item of episode {pending[0]} is of no episode written")
    finally:
        bar.close()
