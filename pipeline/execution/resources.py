"""What one Ray actor asks for, against what the cluster's nodes have: refused before submitting.

Ray queues an actor that no node can hold and waits for ever (a GPU per actor on a cluster
without a GPU, more CPUs per actor than any node has), and Ray Data waits with it, silently. So
before anything is submitted the request is compared with each node's totals (an actor lives on
one node: the cluster's sum is not the measure) and refused with the figures. An autoscaling
cluster that can add a node able to hold it is waited for instead, for `ray.start_timeout_s`;
the same bound holds for actors that are placeable but do not start (a busy cluster, a model
that does not load). Ray-free: `ray_executor` reads the nodes and calls `plan_actors`.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from pipeline.config import RayConfig
from pipeline.errors import ConfigError, S2Error

GIB = 2**30
STEP = 1e-4  # Ray's resource precision: quantities are multiples of 0.0001
SHOWN = ("CPU", "GPU", "memory")  # the node resources an actor may ask for, in messages
KEYS = {"CPU": "cpus_per_actor", "GPU": "num_gpus_per_actor", "memory": "memory_gib_per_actor"}


class RayError(S2Error):
    """Ray could not start, reach its cluster, or run the task."""


def figure(value: float, places: int) -> str:
    """`value` with at most `places` decimals, no trailing zeros: 2, 0.5, 2.01."""
    return f"{value:.{places}f}".rstrip("0").rstrip(".") or "0"


def amount(name: str, value: float) -> str:
    """`2 GPUs`, `1 CPU`, `0.5 CPUs`, `2.01 GiB memory`: a figure with its unit."""
    if name == "memory":
        return f"{figure(value / GIB, 2)} GiB memory"
    return f"{figure(value, 4)} {name}" + ("" if value == 1 else "s")


def shape(resources: Mapping[str, float]) -> str:
    """A node (or a request) as `[4 CPUs, 0 GPUs, 15.2 GiB memory]`."""
    return "[" + ", ".join(amount(n, float(resources.get(n, 0))) for n in SHOWN) + "]"


def shapes(nodes: Sequence[Mapping[str, float]], most: int = 3) -> str:
    """The cluster's nodes grouped by shape, largest groups first: `2 x [...], 1 x [...]`."""
    counts = Counter(shape(n) for n in nodes)
    shown = [f"{c} x {s}" for s, c in counts.most_common(most)]
    if len(counts) > most:
        shown.append(f"and {len(counts) - most} more kinds")
    return ", ".join(shown) or "none alive"


@dataclass(frozen=True)
class Request:
    """One actor's reservation, as Ray counts it: CPUs, GPUs, memory in bytes."""

    cpus: float
    gpus: float
    memory: float

    @classmethod
    def of(cls, cfg: RayConfig) -> Request:
        """The request `ray.*` describes, once Ray's rules on the numbers hold (else refused)."""
        for name, value in (("CPU", cfg.cpus_per_actor), ("GPU", cfg.num_gpus_per_actor)):
            if abs(value / STEP - round(value / STEP)) > 1e-6:
                raise ConfigError(
                    f"ray.{KEYS[name]} is {value!r}; Ray counts {name}s in steps of 0.0001: "
                    f"round it (e.g. {max(STEP, round(value, 4)):g})"
                )
        if cfg.num_gpus_per_actor > 1 and not float(cfg.num_gpus_per_actor).is_integer():
            raise ConfigError(
                f"ray.num_gpus_per_actor is {cfg.num_gpus_per_actor:g}; Ray shares one GPU "
                "among actors (a fraction up to 1) or gives an actor whole GPUs: use 1 or less, "
                "or a whole number"
            )
        return cls(
            cfg.cpus_per_actor, cfg.num_gpus_per_actor, round(cfg.memory_gib_per_actor * GIB)
        )

    def amounts(self) -> dict[str, float]:
        """Ray resource name -> quantity, for what is asked for at all."""
        asked = {"CPU": self.cpus, "GPU": self.gpus, "memory": self.memory}
        return {k: v for k, v in asked.items() if v > 0}

    def ray_args(self) -> dict[str, float]:
        """The reservation as Ray's remote options take it."""
        args: dict[str, float] = {"num_cpus": self.cpus}
        if self.gpus:
            args["num_gpus"] = self.gpus
        if self.memory:
            args["memory"] = self.memory
        return args

    def text(self) -> str:
        return " and ".join(amount(n, v) for n, v in self.amounts().items()) or "no resources"


def capacity(request: Request, resources: Mapping[str, float], limit: int) -> int:
    """How many actors of `request` a node of `resources` holds (at most `limit`)."""
    held = limit
    for name, want in request.amounts().items():
        held = min(held, math.floor(float(resources.get(name, 0)) / want + 1e-9))
    return max(0, held)


@dataclass(frozen=True)
class NodeType:
    """A kind of node an autoscaler may add (its resources; `max_count` -1: no limit)."""

    name: str
    resources: Mapping[str, float]
    max_count: int


@dataclass(frozen=True)
class Autoscaler:
    """What Ray tells of an autoscaler: its node types, when it publishes them (v2)."""

    node_types: tuple[NodeType, ...] | None  # None: one runs, its node types are not known


@dataclass(frozen=True)
class Plan:
    """How many actors to start, and whether the start waits for an autoscaler."""

    actors: int
    waits: bool  # for nodes the autoscaler is to add
    note: str | None  # what to tell the user before submitting (a warning)


AUTO_LIMIT = 1024  # `ray.actors: null`: as many actors as the nodes hold, at most this many


def plan_actors(
    cfg: RayConfig, nodes: Sequence[Mapping[str, float]], autoscaler: Autoscaler | None
) -> Plan:
    """The actor pool `cfg` asks for on a cluster of alive `nodes` (their total resources);
    a RayError with the figures when no node can ever hold one actor."""
    request = Request.of(cfg)
    wanted = cfg.actors if cfg.actors is not None else AUTO_LIMIT
    held = [capacity(request, n, wanted) for n in nodes]
    total = min(wanted, sum(held))
    if total >= wanted or (cfg.actors is None and total > 0):
        return Plan(total, waits=False, note=None)  # null actors: as many as the nodes hold
    if total == 0:
        problem = _shortfall(request, nodes)
        if autoscaler is None:
            raise RayError(problem)
        types = autoscaler.node_types
        if types is not None:
            fit = [t for t in types if t.max_count != 0 and capacity(request, t.resources, 1)]
            if not fit:
                kinds = ", ".join(f"{t.name} {shape(t.resources)}" for t in types[:3])
                raise RayError(
                    f"{problem}; nor can the autoscaler add one (its node types: {kinds})"
                )
            added = (
                f"the autoscaler can add a node that can ({fit[0].name} {shape(fit[0].resources)})"
            )
        else:
            added = "an autoscaler runs and may add one"
        return Plan(
            cfg.actors or 1,
            waits=True,
            note=f"Ray: no node can hold an actor now ({request.text()} each); {added}: "
            f"waiting up to {cfg.start_timeout_s:g} s (ray.start_timeout_s)",
        )
    if autoscaler is not None:
        return Plan(
            wanted,
            waits=True,
            note=f"Ray: the nodes hold {total} of the {cfg.actors} actors (ray.actors) now; "
            f"waiting up to {cfg.start_timeout_s:g} s for the autoscaler to add nodes",
        )
    return Plan(
        total,
        waits=False,
        note=f"Ray: ray.actors is {cfg.actors} but the cluster's nodes hold {total} "
        f"actor{'s' if total != 1 else ''} of "
        f"{request.text()} each (nodes: {shapes(nodes)}); running {total}",
    )


def _shortfall(request: Request, nodes: Sequence[Mapping[str, float]]) -> str:
    """Why no node holds one actor: the resource that no node has enough of, or the mix."""
    listing = f"nodes: {shapes(nodes)}"
    for name, want in request.amounts().items():
        most = max((float(n.get(name, 0)) for n in nodes), default=0.0)
        if most < want - 1e-9:
            key = f"ray.{KEYS[name]}"
            if name == "GPU" and most == 0:
                fix = f"set {key}: 0 to run on CPUs, or use a cluster with a GPU node"
            else:
                limit = figure(most / GIB, 2) if name == "memory" else figure(most, 4)
                fix = f"set {key} to at most {limit}, or add a node with {amount(name, want)}"
            return (
                f"Ray: each actor asks for {amount(name, want)} ({key}); the cluster's largest "
                f"node has {amount(name, most)} ({listing}); {fix}"
            )
    return (
        f"Ray: each actor asks for {request.text()} together; no single node has all of it "
        f"({listing}); lower {', '.join('ray.' + KEYS[n] for n in request.amounts())} to what "
        "one node has"
    )


def start_timeout(cfg: RayConfig, plan: Plan, free: Mapping[str, float]) -> RayError:
    """The error when the actors did not start within `ray.start_timeout_s`."""
    request = Request.of(cfg)
    if plan.waits:
        return RayError(
            f"Ray: no node for the actors ({request.text()} each) joined within "
            f"{cfg.start_timeout_s:g} s (ray.start_timeout_s); see `ray status` for what the "
            "autoscaler is doing, or raise ray.start_timeout_s"
        )
    return RayError(
        f"Ray: {plan.actors} actor{'s' if plan.actors != 1 else ''} ({request.text()} each) "
        f"did not start and load the model within {cfg.start_timeout_s:g} s "
        f"(ray.start_timeout_s); the cluster has {shape(free)} free now: other work holds the "
        "rest, or the model loads slowly. Wait, lower ray.actors, or raise ray.start_timeout_s"
    )
