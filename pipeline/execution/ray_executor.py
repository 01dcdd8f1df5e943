"""Ray: the only module that imports it. Runs a model task over work items on an actor pool.

`RayExecutor` is a context manager: a bare `ray.init()` (a local instance, or the cluster that
`RAY_ADDRESS` / `ray.address` names, KubeRay included) on entry, `ray.shutdown()` on the way out,
error and Ctrl-C included. `map` streams items through Ray Data: one work item a block, a fixed
pool of actors (`compute=ActorPoolStrategy`) that each load the model once, results back in
item order (`preserve_order`), so the driver alone writes the store. Each actor reads its own
frames from the store; two calls run in it at once, so reading the next item overlaps with
inference on this one (`pipeline.stages.tasks` serialises the model). Ray would run
torch on `num_cpus` threads in an actor; the thread count is set explicitly instead.

Before anything is submitted, what one actor asks for is compared with the nodes Ray reports
and refused with the figures when no node can hold it (`resources.plan_actors`: Ray would queue
it for ever); the actors then have `ray.start_timeout_s` to start (Ray Data's
`wait_for_min_actors_s`), an autoscaler's new node included.

Where the actors' frames come from is `ray.frames_from`: each actor reads them from the input
store's path (`store`: nothing but results travels), or, for nodes that cannot see that path
(a laptop driving a KubeRay cluster, cloud nodes), the driver reads each item's frames, puts
them in Ray's object store and hands them to an actor of a pool of its own (`driver`: at most
two items per actor in flight, results taken in item order, so memory stays flat); `auto`
probes every node that can hold an actor for the store (its content id at that path) and
reads from the store when all of them see it.

A worker that dies (a node lost, an out-of-memory kill) is restarted and its item retried:
Ray Data's actor pools do both by default, and the driver's pool asks Ray for both. Tests
inject such a death with S2_FAULT_KILL_ITEM=K and S2_FAULT_DIR=D: the actor that takes item K
first exits hard, once (a marker in D).
"""

from __future__ import annotations

import json
import logging
import math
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
from pipeline.execution.resources import (
    Autoscaler,
    NodeType,
    Plan,
    RayError,
    Request,
    capacity,
    plan_actors,
    start_timeout,
)
from pipeline.execution.threads import model_threads
from pipeline.execution.work import FrameReader, Frames, Result, Task, WorkItem
from pipeline.process import openmp_env

log = logging.getLogger(__name__)

FAULT_ITEM, FAULT_DIR = "S2_FAULT_KILL_ITEM", "S2_FAULT_DIR"
_QUIET = {"TRANSFORMERS_VERBOSITY": "error", "TOKENIZERS_PARALLELISM": "false"}
__all__ = ["RayError", "RayExecutor", "check_cluster"]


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


class _Shipped:
    """The driver's pool's actor: one model, called with an item and the frames shipped to it."""

    def __init__(self, task: Task, threads: int | None) -> None:
        import torch
        import transformers

        torch.set_num_threads(threads or max(1, os.cpu_count() or 1))
        transformers.utils.logging.disable_progress_bar()
        logging.getLogger("pipeline").setLevel(logging.ERROR)
        self.run = task.open()

    def ready(self) -> bool:
        return True

    def compute(self, index: int, item: WorkItem, frames: Frames) -> Result:
        _maybe_fail(index)
        return self.run(item, frames)


def _sees(path: str, content: str | None) -> bool:
    """Whether this node reads the store the driver means at `path` (a probe task)."""
    from pipeline.store import Store

    try:
        return Store(path, "imported").content == content
    except Exception:  # absent, unreadable, another store: the driver ships the frames
        return False


class RayExecutor:
    """Ray for the length of a `with` block; `map` runs a task on an actor pool."""

    def __init__(self, cfg: RayConfig) -> None:
        self.cfg = cfg
        self.started = False
        self.plan: Plan | None = None

    def __enter__(self) -> RayExecutor:
        import ray

        if not ray.is_initialized():  # else e.g. a caller's session: theirs to shut down
            self._init()
        try:
            self.plan = self._plan()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _plan(self) -> Plan:
        plan = check_cluster(self.cfg)
        if plan.note:  # said before the stage draws its progress bar
            log.warning("%s", plan.note)
        return plan

    def _init(self) -> None:
        import ray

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

    def map(self, task: Task, items: Sequence[WorkItem]) -> Iterator[Result]:
        import ray
        from ray.data import ActorPoolStrategy, DataContext

        if not items:
            return
        plan = self.plan or self._plan()
        if self._frames_from(task, plan) == "driver":
            yield from self._ship(task, items, plan)
            return
        for handler in logging.getLogger("ray.data").handlers:  # its console: plans, timings,
            if not isinstance(handler, logging.FileHandler):  # errors we report ourselves
                handler.setLevel(logging.CRITICAL)
        ctx = DataContext.get_current()
        ctx.execution_options.preserve_order = True
        ctx.enable_progress_bars = False  # the stage draws its own, in frames
        # Every actor must start within the bound (Ray Data's default waits for ever). Set
        # before the dataset is made: a dataset keeps the context it was made under.
        ctx.wait_for_min_actors_s = max(1, math.ceil(self.cfg.start_timeout_s))
        rows = ray.data.from_items(
            [{"index": i} for i in range(len(items))], override_num_blocks=len(items)
        )
        remote: dict[str, Any] = dict(Request.of(self.cfg).ray_args())
        actors = min(plan.actors, len(items))
        log.info(
            "Ray: %d actor(s) (%s each), %d torch thread(s) each",
            actors,
            Request.of(self.cfg).text(),
            self.threads(),
        )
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
            **remote,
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
            if _timed_out(exc):
                raise start_timeout(self.cfg, plan, _free()) from None
            raise _user_error(exc) from None

    def _frames_from(self, task: Task, plan: Plan) -> str:
        """`ray.frames_from`, `auto` resolved: `store` when every node that can hold an actor
        reads the same store at the task's path (one probe task per node), else `driver`."""
        if self.cfg.frames_from != "auto":
            return self.cfg.frames_from
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        here = ray.get_runtime_context().get_node_id()
        request = Request.of(self.cfg)
        try:
            nodes = [
                n["NodeID"]
                for n in ray.nodes()
                if n.get("Alive") and capacity(request, dict(n["Resources"]), 1)
            ]
        except Exception:  # a client that cannot list the nodes: nothing known, so ship
            return "driver"
        if not nodes or nodes == [here]:
            return "store"  # the driver's own node (an autoscaler's new node is probed later)
        content = FrameReader(task.store, task.cameras).content()
        probe = ray.remote(num_cpus=0, max_retries=0)(_sees)
        refs = [
            probe.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=False)
            ).remote(task.store, content)
            for node in nodes
        ]
        try:
            seen = ray.get(refs, timeout=max(1.0, self.cfg.start_timeout_s))
        except Exception as exc:
            log.debug("Ray: probing the nodes for %s failed (%s)", task.store, exc)
            seen = [False]
        blind = len(seen) - sum(bool(s) for s in seen)
        if blind:
            log.info(
                "Ray: %d of %d node(s) cannot read %s; the driver ships the frames "
                "(ray.frames_from)",
                blind,
                len(seen),
                task.store,
            )
            return "driver"
        return "store"

    def _ship(self, task: Task, items: Sequence[WorkItem], plan: Plan) -> Iterator[Result]:
        """The items on a pool of `_Shipped` actors, their frames read here and put in Ray's
        object store: at most two items per actor in flight, results yielded in item order."""
        import ray

        n = min(plan.actors, len(items))
        log.info(
            "Ray: %d actor(s) (%s each), %d torch thread(s) each; frames shipped by the driver",
            n,
            Request.of(self.cfg).text(),
            self.threads(),
        )
        remote = ray.remote(_Shipped).options(
            **Request.of(self.cfg).ray_args(),
            max_restarts=-1,
            max_task_retries=-1,
            max_concurrency=2,  # one call receives its frames while the other infers
        )
        actors: list[Any] = [remote.remote(task, self.threads()) for _ in range(n)]
        read = FrameReader(task.store, task.cameras)
        try:
            try:
                ready = [a.ready.remote() for a in actors]
                _, waiting = ray.wait(ready, num_returns=n, timeout=self.cfg.start_timeout_s)
                if waiting:
                    raise start_timeout(self.cfg, plan, _free())
                ray.get(ready)  # a constructor's error (weights that do not load) is raised
                yield from _ordered(actors, items, read)
            except S2Error:
                raise
            except Exception as exc:
                raise _user_error(exc) from None
        finally:
            for actor in actors:
                ray.kill(actor)


def _ordered(
    actors: Sequence[Any], items: Sequence[WorkItem], read: FrameReader
) -> Iterator[Result]:
    """Submit item after item to the least busy actor (at most 2 calls each), their frames
    read here, and yield the results in item order: at most 2 items per actor are read and
    not yet yielded, whatever the number of items."""
    import ray

    load = [0] * len(actors)
    calls: dict[Any, int] = {}  # result ref -> actor
    order: dict[int, Any] = {}  # item index -> result ref, until yielded
    head = submitted = 0
    while head < len(items):
        while submitted < len(items) and submitted - head < 2 * len(actors) and min(load) < 2:
            a = load.index(min(load))
            frames: Mapping[str, np.ndarray] = read(items[submitted])
            ref = actors[a].compute.remote(submitted, items[submitted], ray.put(dict(frames)))
            calls[ref], order[submitted] = a, ref
            load[a] += 1
            submitted += 1
        done, _ = ray.wait(list(calls), num_returns=1)
        for ref in done:
            load[calls.pop(ref)] -= 1
        while head < submitted and order[head] not in calls:
            yield ray.get(order.pop(head))
            head += 1


def check_cluster(cfg: RayConfig) -> Plan:
    """The actor pool to start on the cluster Ray is connected to (`ray.init` done); a
    RayError with the figures when no node can hold one actor and no autoscaler can add one."""
    import ray

    try:
        nodes = [dict(n["Resources"]) for n in ray.nodes() if n.get("Alive")]
    except Exception as exc:  # a client connection that cannot list nodes: the bound remains
        log.debug("Ray: cannot list the nodes (%s); the start bound alone applies", exc)
        return Plan(cfg.actors or 1, waits=False, note=None)
    return plan_actors(cfg, nodes, _autoscaler())


def _autoscaler() -> Autoscaler | None:
    """The cluster's autoscaler as Ray exposes it: the node groups an autoscaler (v2, KubeRay)
    publishes in the GCS, or the report a v1 autoscaler adds to the monitor's status."""
    try:
        from ray._private.state import state

        config = state.get_cluster_config()
    except Exception:
        config = None
    if config is not None:
        groups = [g for g in config.node_group_configs if g.resources and g.max_count != 0]
        if any(g.max_count == -1 or g.max_count > g.min_count for g in groups):
            types = (NodeType(g.name, dict(g.resources), g.max_count) for g in groups)
            return Autoscaler(tuple(types))
    try:
        from ray._private import ray_constants
        from ray.experimental.internal_kv import _internal_kv_get

        raw = _internal_kv_get(ray_constants.DEBUG_AUTOSCALING_STATUS)
        report = json.loads(raw).get("autoscaler_report") if raw else None
    except Exception:
        report = None
    # A cluster started by hand has a read-only one too, which names each node's type after the
    # node ("node_<id>") and never adds a node.
    mapping = (report or {}).get("node_type_mapping") or {}
    if any(kind != f"node_{node}" for node, kind in mapping.items()):
        return Autoscaler(None)
    return None


def _free() -> dict[str, float]:
    import ray

    try:
        return dict(ray.available_resources())
    except Exception:
        return {}


def _timed_out(exc: BaseException) -> bool:
    """Ray Data's own error when the actors did not start within `wait_for_min_actors_s`."""
    from ray.exceptions import GetTimeoutError

    seen: BaseException | None = exc
    for _ in range(32):  # a chain, not a loop
        if seen is None:
            break
        if isinstance(seen, GetTimeoutError) or "Timed out while starting actors" in str(seen):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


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
