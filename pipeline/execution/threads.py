"""torch's thread count for model work: one rule (`model_threads`) for Ray actors and local
runs, since the bits of a model's output depend on it (docs/DESIGN.md, "What is
reproducible"), and a block that runs torch on a given count and then restores the caller's."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

from pipeline.config import RayConfig


def model_threads(ray: RayConfig) -> int:
    """torch threads for model work, in a Ray actor and in a local run alike:
    `ray.threads_per_actor`, else this node's cores shared among `ray.actors`."""
    if ray.threads_per_actor is not None:
        return ray.threads_per_actor
    return max(1, (os.cpu_count() or 1) // ray.actors)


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
