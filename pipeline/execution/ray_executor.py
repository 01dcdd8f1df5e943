"""Ray: the only module that imports it. Runs a model task over work items on an actor pool.

`RayExecutor` is a context manager: a bare `ray.init()` (a local instance, or the cluster that
`RAY_ADDRESS` / `ray.address` names, KubeRay included) on entry, `ray.shutdown()` on the way out,
error and Ctrl-C included. `map` streams items through Ray Data: one work item a block, a fixed
pool of actors (`compute=ActorPoolStrategy`) that each load the model once, results back in
item order (`preserve_order`), so the driver alone writes the store. Each actor reads its own
frames from the store; two calls run in it at once, so reading the next item overlaps with
inference on this one (`pipeline.stages.tasks` serialises the model). Ray would run
torch on `num_cpus` threads in an actor; the thread count is set explicitly instead.

A worker that dies (a node lost, an out-of-memory kill) is restarted and its item retried:
Ray Data's actor pools do both by default. Tests inject such a death with S2_FAULT_KILL_ITEM=K
and S2_FAULT_DIR=D: the actor that takes item K first exits hard, once (a marker in D).
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from pipeline import errors
from pipeline.config import RayConfig
from pipeline.errors import S2Error
from pipeline.execution.threads import model_threads
from pipeline.execution.work import Result, Task, WorkItem
from pipeline.process import openmp_env

log = logging.getLogger(__name__)

FAULT_ITEM, FAULT_DIR = "S2_FAULT_KILL_ITEM", "S2_FAULT_DIR"
_QUIET = {"TRANSFORMERS_VERBOSITY": "error", "TOKENIZERS_PARALLELISM": "false"}


class RayError(S2Error):
    """Ray could not start, reach its cluster, or run the task."""


def _maybe_fail(index: int) -> None:
    """Fault injection for tests: die like a lost worker on item S2_FAULT_KILL_ITEM, once."""
    target, where = os.environ.get(FAULT_ITEM), os.environ.get(FAULT_DIR)
    if target is None or where is None or int(target) != index:
        return
    marker = Path(where) / f"killed-{index}"
    try:
        marker.touch(exist_ok=False)
    except FileExistsError:
        return
    os._exit(1)


class _Actor:
    """One model per actor; Ray Data calls it with one work item's index at a time."""

    def __init__(self, task: Task, items: Sequence[WorkItem], threads: int | None) -> None:
        import torch
        import transformers

        torch.set_num_threads(threads or max(1, os.cpu_count() or 1))
        transformers.utils.logging.disable_progress_bar()
        logging.getLogger("pipeline").setLevel(logging.ERROR)  # the driver has said it already
        self.items = items
        self.run = task.open()

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        index = int(batch["index"][0])
        _maybe_fail(index)
        result = self.run(self.items[index])
        return {"index": np.array([index]), **{k: v[None] for k, v in result.items()}}


class RayExecutor:
    """Ray for the length of a `with` block; `map` runs a task on an actor pool."""

    def __init__(self, cfg: RayConfig) -> None:
        self.cfg = cfg
        self.started = False

    def __enter__(self) -> RayExecutor:
        import ray

        if ray.is_initialized():  # e.g. a caller's session: theirs to shut down
            return self
        env = {**_QUIET, **openmp_env()}  # before torch starts in the actor
        env.update({k: os.environ[k] for k in (FAULT_ITEM, FAULT_DIR) if k in os.environ})
        try:
            ray.init(
                address=self.cfg.address,
                include_dashboard=False,
                logging_level=logging.WARNING,
                log_to_driver=False,  # workers' errors come back as exceptions, said once
                runtime_env={"env_vars": env},
            )
        except Exception as exc:  # ConnectionError, RuntimeError, ValueError, ...
            where = self.cfg.address or os.environ.get("RAY_ADDRESS") or "a local instance"
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RayError(
                f"Ray: cannot start or reach {where} ({first[:200]}); check ray.address in "
                "params.yaml and RAY_ADDRESS, or that `ray status` answers"
            ) from None
        self.started = True
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self.started:
            import ray

            ray.shutdown()
            self.started = False

    def threads(self) -> int:
        """torch threads per actor: the rule a local run follows too (`model_threads`)."""
        return model_threads(self.cfg)

    def actors(self, items: int) -> int:
        """The pool's size for `items` work items, from the cluster Ray reports now."""
        import ray

        return pool_size(self.cfg, ray.cluster_resources(), items)

    def map(self, task: Task, items: Sequence[WorkItem]) -> Iterator[Result]:
        import ray
        from ray.data import ActorPoolStrategy, DataContext

        if not items:
            return
        for handler in logging.getLogger("ray.data").handlers:  # its console: plans, timings,
            if not isinstance(handler, logging.FileHandler):  # errors we report ourselves
                handler.setLevel(logging.CRITICAL)
        ctx = DataContext.get_current()
        ctx.execution_options.preserve_order = True
        ctx.enable_progress_bars = False  # the stage draws its own, in frames
        rows = ray.data.from_items(
            [{"index": i} for i in range(len(items))], override_num_blocks=len(items)
        )
        actors = self.actors(len(items))
        log.info(
            "Ray: %d actor(s), each %g CPU, %g GPU, %d torch thread(s)",
            actors,
            self.cfg.cpus_per_actor,
            self.cfg.num_gpus_per_actor,
            self.threads(),
        )
        extra: dict[str, Any] = {}
        if self.cfg.num_gpus_per_actor:
            extra["num_gpus"] = self.cfg.num_gpus_per_actor
        ds = rows.map_batches(
            _Actor,
            fn_constructor_args=(task, list(items), self.threads()),
            batch_size=1,
            batch_format="numpy",
            compute=ActorPoolStrategy(
                size=actors,
                max_concurrent_calls_per_actor=2,
                enable_true_multi_threading=True,
            ),
            num_cpus=self.cfg.cpus_per_actor,
            **extra,
        )
        expected = 0
        try:
            for batch in ds.iter_batches(batch_size=None, batch_format="numpy"):
                for row in range(len(batch["index"])):
                    if int(batch["index"][row]) != expected:  # preserve_order guarantees this
                        raise RayError(f"Ray returned item {batch['index'][row]}, not {expected}")
                    expected += 1
                    yield {k: v[row] for k, v in batch.items() if k != "index"}
        except S2Error:
            raise
        except Exception as exc:  # RayTaskError, ActorDiedError, ... around the real cause
            raise _user_error(exc) from None


def pool_size(cfg: RayConfig, resources: Mapping[str, float], items: int) -> int:
    """`ray.actors`, or when null as many actors as the cluster's CPUs and GPUs fit (one per
    `cpus_per_actor` and `num_gpus_per_actor`); never more than there are work items."""
    if cfg.actors is not None:
        wanted = cfg.actors
    else:
        fits = [
            int((resources.get(name, 0.0) + 1e-9) // each)
            for name, each in (("CPU", cfg.cpus_per_actor), ("GPU", cfg.num_gpus_per_actor))
            if each > 0
        ]
        wanted = min(fits) if fits else 1
    return max(1, min(wanted, items))


def _user_error(exc: BaseException) -> S2Error:
    """The S2Error a worker raised (bad input found in the worker), else one line on Ray."""
    seen: BaseException | None = exc
    while seen is not None:
        cause = getattr(seen, "cause", None)
        if isinstance(cause, S2Error):
            return type(cause)(str(cause))
        seen = cause if isinstance(cause, BaseException) else seen.__cause__
    text = str(exc)
    found = re.findall(r"pipeline\.errors\.(\w+): (.+)", text)
    if found:
        name, message = found[-1]
        cls = getattr(errors, name, None)
        if isinstance(cls, type) and issubclass(cls, S2Error):
            return cls(message.strip())
    # Not a user error: name the worker's own exception (its last "XError: ..." line).
    raised = re.findall(r"^(\w+(?:Error|Exception|Interrupt)): (.*)$", text, re.M)
    what = ": ".join(raised[-1]) if raised else text.strip().splitlines()[0] if text else ""
    return RayError(
        f"Ray: a worker failed: {what[:300] or type(exc).__name__} (--debug or the "
        "Ray logs show where)"
    )
