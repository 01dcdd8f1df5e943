"""Running work over a store's frames: work items, tasks, executors (this process, or Ray).

Below the stages that use it and above the store: it knows work items and executors, never
models. `ray_executor` is the only module of the project that imports Ray.
"""

from pipeline.execution.executors import LocalExecutor, executor_for
from pipeline.execution.threads import model_threads, torch_threads
from pipeline.execution.work import (
    Executor,
    FrameReader,
    Frames,
    Result,
    Run,
    Task,
    WorkItem,
    plan_items,
    run_tasks,
)

__all__ = [
    "Executor",
    "FrameReader",
    "Frames",
    "LocalExecutor",
    "Result",
    "Run",
    "Task",
    "WorkItem",
    "executor_for",
    "model_threads",
    "plan_items",
    "run_tasks",
    "torch_threads",
]
