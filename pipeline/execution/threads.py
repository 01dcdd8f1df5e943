"""torch's thread count, chosen on purpose in every process that runs torch.

Two rules, because the two kinds of torch work want different things (docs/DESIGN.md,
"Threads"):

- Model features (depth@, segment@, `S2Policy`'s features): `model_threads`, one count for
  Ray actors and local runs alike (default 1 thread; the frames are shared among actors), since
  the bits of a model's output depend on the thread count ("What is reproducible").
- Training and closed-loop evaluation: a loop of like steps whose bits do not need to match
  another process's, so `ThreadGovernor` measures the steps and keeps the count that is fastest
  now. No fixed count wins both ways on a shared machine: on 2 cores a training step takes
  0.17 s on 2 threads and 0.28 s on 1 when the machine is quiet, but 0.59 s and 0.27 s beside
  one busy process (2 threads then wait on each other through a core they do not have).

OpenMP's settings are made before torch starts, in every process (`pipeline/process.py`).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator

from pipeline.config import RayConfig
from pipeline.process import cores


def model_threads(ray: RayConfig) -> int:
    """torch threads for model work, in a Ray actor and in a local run alike:
    `ray.threads_per_actor` (default 1), or when set to null this node's cores shared among
    `ray.actors` (null actors: one per core, so 1)."""
    if ray.threads_per_actor is not None:
        return ray.threads_per_actor
    return max(1, (os.cpu_count() or 1) // (ray.actors or os.cpu_count() or 1))


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """torch on `threads` threads inside the block (None: as the caller set it), then back."""
    if threads is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class ThreadGovernor:
    """Chooses torch's thread count for a loop of like steps by timing them.

    The candidates are `most` threads, half of it, ... down to 1. The loop runs on the fastest
    count measured so far and, every `probe_every` steps (sooner when a step takes much longer
    than usual: the machine got busy), runs one step on a neighbouring count; it moves there
    when that step was clearly faster. Step times are kept as moving averages per count, so one
    noisy step does not decide. A probe costs one step at a slower count now and then (about 1%
    of a quiet run's time); the gain under load is several-fold. `fixed` pins the count instead.
    """

    WARMUP = 2  # first steps allocate and warm caches: not timed
    SMOOTH = 0.3  # weight of a new sample in a count's moving average
    MARGIN = 0.9  # a neighbour must be this much faster to win
    JUMP = 1.6  # a step this much slower than its count's average triggers a probe

    def __init__(
        self, most: int | None = None, *, fixed: int | None = None, probe_every: int = 20
    ) -> None:
        top = fixed or most or cores()
        ladder = [top]
        while ladder[-1] > 1 and fixed is None:
            ladder.append(max(1, ladder[-1] // 2))
        self.ladder = ladder
        self.fixed = fixed is not None
        self.probe_every = probe_every
        self.cost: dict[int, float] = {}  # threads -> moving average of seconds per unit
        self.at = 0  # index into ladder: the count the loop runs on
        self.steps = 0
        self.since_probe = 0
        self.interval = probe_every
        self.slow = 0
        self.direction = 1  # the next probe goes down (+1) or up (-1) the ladder

    @property
    def threads(self) -> int:
        return self.ladder[self.at]

    def describe(self) -> str:
        """Where it settled and what it measured, for the log."""
        costs = ", ".join(f"{n}: {c * 1e3:.0f} ms" for n, c in sorted(self.cost.items()))
        how = "fixed" if self.fixed else "measured"
        return f"{self.threads} ({how}; per step {costs or 'none timed'})"

    def choose(self) -> int:
        """The thread count for the coming step: where the loop runs, or a probe."""
        return self.ladder[self._next()]

    def _next(self) -> int:
        if self.fixed or len(self.ladder) == 1 or self.steps < self.WARMUP:
            return self.at
        due = self.since_probe >= self.interval or self.slow >= 2
        if self.threads not in self.cost or not due:
            return self.at
        probe = self.at + self.direction
        if not 0 <= probe < len(self.ladder):
            self.direction = -self.direction
            probe = self.at + self.direction
        return probe

    @contextlib.contextmanager
    def step(self, units: float = 1.0) -> Iterator[int]:
        """Run one step inside the block on the chosen count (yielded); `units`: its size
        (frames in a batch), so steps of different sizes compare per unit."""
        import torch

        threads = self.choose()
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        start = time.perf_counter()
        yield threads
        self.record(threads, (time.perf_counter() - start) / max(units, 1e-9))

    def record(self, threads: int, seconds: float) -> None:
        """A step's time per unit on `threads` threads (the count `choose` gave)."""
        self.steps += 1
        if self.steps <= self.WARMUP:
            return
        index = self.ladder.index(threads)
        old = self.cost.get(threads)
        if index == self.at:
            self.cost[threads] = seconds if old is None else old + self.SMOOTH * (seconds - old)
            self.since_probe += 1
            self.slow = self.slow + 1 if old is not None and seconds > self.JUMP * old else 0
            return
        # A probe: a fresh sample (an old average would be stale); move if clearly faster.
        self.cost[threads] = seconds
        self.since_probe, self.slow = 0, 0
        here = self.cost[self.threads]
        if seconds < self.MARGIN * here:
            self.at = index
            self.interval = self.probe_every
        else:
            self.direction = -self.direction
            self.interval = min(self.interval * 2, 8 * self.probe_every)  # stable: probe less


@contextlib.contextmanager
def governed(fixed: int | None = None) -> Iterator[ThreadGovernor]:
    """A `ThreadGovernor` for one loop: the caller's torch thread count is its ceiling (a test or
    `OMP_NUM_THREADS=1` keeps 1), and that count is restored when the loop ends."""
    import torch

    before = torch.get_num_threads()
    try:
        yield ThreadGovernor(before, fixed=fixed)
    finally:
        torch.set_num_threads(before)
