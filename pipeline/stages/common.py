"""What the derived stages share: choosing cameras, the executor, and the model stage's frame."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline import schema
from pipeline.errors import ConfigError, StoreError
from pipeline.execution import (
    Executor,
    Result,
    Task,
    plan_items,
    run_tasks,
)
from pipeline.features.encoder import SMOKE_WARNING
from pipeline.stages.report import StageReport
from pipeline.store import Store, StoreWriter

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


def run_model_stage(
    *,
    stage: str,
    kind: str,
    imported: Store,
    out: Path,
    task: Task,
    frames_per_task: int,
    executor: Executor,
    attrs: dict[str, Any],
    finish: Callable[[Result], Result] | None = None,
    observe: Callable[[Result], None] | None = None,
    force: bool,
    progress: bool,
) -> StageReport:
    """Run `task` over every frame of `imported` and commit a `kind` store at `out`."""
    smoke = bool(attrs.get(schema.ATTR_SMOKE))
    if smoke:
        log.warning("%s: %s", stage, SMOKE_WARNING)
    items = plan_items(imported, frames_per_task, task.batch)
    with StoreWriter(out, kind, force=force, inputs=[imported.path]) as writer:
        run_tasks(
            executor,
            task,
            items,
            writer,
            finish=finish,
            observe=observe,
            desc=stage,
            progress=progress,
        )
        writer.copy_episode_meta(imported)
        writer.commit(attrs)
    return StageReport(stage, out, imported.n_episodes, imported.n_frames, smoke=smoke)
