"""What the derived stages share: choosing cameras, and the model stage's frame (the executor,
started only for episodes the feature cache does not hold)."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from pipeline import schema
from pipeline.config import RayConfig
from pipeline.errors import ConfigError, StoreError
from pipeline.execution import (
    Executor,
    Result,
    Task,
    WorkItem,
    executor_for,
    plan_items,
    run_tasks,
)
from pipeline.features.encoder import SMOKE_WARNING
from pipeline.stages.cache import StageKey, plan
from pipeline.stages.report import StageReport
from pipeline.store import Store, StoreWriter
from pipeline.store.cache import Entry

log = logging.getLogger(__name__)


def select_cameras(store: Store, asked: Sequence[str] | None, where: str) -> list[str]:
    """The cameras a stage covers: `asked`, each checked, or every camera of the store."""
    have = store.cameras()
    if not have:
        raise StoreError(
            f"{store.path}: has no camera array (uint8 (T,H,W,3)); import a source with a camera"
        )
    if asked is None:
        return have
    missing = [c for c in asked if c not in have]
    if missing:
        raise ConfigError(
            f"{where}: camera {missing[0]!r} is not in {store.path} (cameras: {', '.join(have)})"
        )
    return list(dict.fromkeys(asked))


FAULT_KILL_AFTER = "S2_FAULT_KILL_AFTER_EPISODES"


def _maybe_kill(kept: int) -> None:
    """Fault injection for tests: SIGKILL this stage once it has kept S2_FAULT_KILL_AFTER_EPISODES
    episodes in the feature cache, as a preempted node or an out-of-memory kill would."""
    after = os.environ.get(FAULT_KILL_AFTER)
    if after is not None and kept >= int(after):
        os.kill(os.getpid(), signal.SIGKILL)


class _NoWork:
    """The executor of a run with nothing to compute: starts no Ray, loads no model."""

    def map(self, task: Task, items: Sequence[WorkItem]) -> Iterator[Result]:
        return iter(())


def run_model_stage(
    *,
    stage: str,
    kind: str,
    imported: Store,
    out: Path,
    task: Task,
    ray: RayConfig,
    executor: Executor | None,
    attrs: dict[str, Any],
    key: StageKey | None,
    cameras: list[str],
    finish: Callable[[Result], Result] | None = None,
    observe: Callable[[Result], None] | None = None,
    force: bool,
    progress: bool,
) -> StageReport:
    """Run `task` over every frame of `imported` and commit a `kind` store at `out`.

    With a cache `key` (and no caller's `executor`, whose thread count the key cannot name),
    episodes the feature cache holds are copied from it and the others computed and kept in
    it as they are written; the executor starts only if something is left to compute."""
    smoke = bool(attrs.get(schema.ATTR_SMOKE))
    if smoke:
        log.warning("%s: %s", stage, SMOKE_WARNING)
    found = plan(key, imported, cameras) if key is not None and executor is None else None
    todo = found.misses if found is not None else None
    frames = None if task.whole_episodes else ray.frames_per_task
    items = plan_items(imported, frames, task.batch, todo)
    if found is not None:
        log.info(
            "%s: %d of %d episodes to compute, %d from the feature cache (%s)",
            stage,
            len(found.misses),
            imported.n_episodes,
            len(found.hits),
            found.cache.root,
        )

    def keep(episode: int) -> Entry:
        assert found is not None
        _maybe_kill(found.cache.written)
        return found.cache.entry(found.keys[episode], found.records[episode])

    with StoreWriter(out, kind, force=force, inputs=[imported.path]) as writer:
        with contextlib.ExitStack() as stack:
            ex = stack.enter_context(executor_for(ray, executor)) if items else _NoWork()
            run_tasks(
                ex,
                task,
                items,
                writer,
                cached=found.hits if found is not None else None,
                keep=keep if found is not None else None,
                finish=finish,
                observe=observe,
                desc=stage,
                progress=progress,
            )
        writer.copy_episode_meta(imported)
        writer.commit(attrs)
    report = StageReport(stage, out, imported.n_episodes, imported.n_frames, smoke=smoke)
    if found is not None:
        report.cached = len(found.hits)
    return report
