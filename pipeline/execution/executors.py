"""Executors: where a task's work items run. `LocalExecutor` here, in this process;
`RayExecutor` (`ray_executor.py`) on an actor pool. `executor_for` picks one from `ray.*`, and
`threads.model_threads` is the one torch thread rule both follow, so they compute the same
bytes."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

from pipeline.config import RayConfig
from pipeline.execution.threads import model_threads, torch_threads
from pipeline.execution.work import Executor, Result, Task, WorkItem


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


@contextlib.contextmanager
def executor_for(ray: RayConfig, given: Executor | None) -> Iterator[Executor]:
    """The executor given, else Ray (started here and shut down on the way out, error or not),
    or this process when `ray.enabled` is false."""
    if given is not None or not ray.enabled:
        yield given if given is not None else LocalExecutor(model_threads(ray))
        return
    from pipeline.execution.ray_executor import RayExecutor

    with RayExecutor(ray) as executor:
        yield executor
