"""The thread rules: the model stages' fixed count, the Ray pool's size, and the governor that
picks the trainer's count by measuring (driven here by a simulated machine, so the test is
exact; benchmarks/threads.py measures the real one)."""

from __future__ import annotations

import pytest

from pipeline.config import RayConfig
from pipeline.execution.resources import plan_actors
from pipeline.execution.threads import ThreadGovernor, model_threads, torch_threads


def test_model_stages_run_one_thread_by_default_whatever_the_actor_count() -> None:
    assert model_threads(RayConfig()) == 1
    assert model_threads(RayConfig(actors=4)) == 1
    assert model_threads(RayConfig(threads_per_actor=3)) == 3


@pytest.mark.parametrize(
    ("cfg", "nodes", "want"),
    [
        (RayConfig(), [{"CPU": 2.0}], 2),  # one actor per CPU
        (RayConfig(), [{"CPU": 1.0}, {"CPU": 1.0}], 2),  # on every node
        (RayConfig(cpus_per_actor=2), [{"CPU": 7.0}], 3),
        (RayConfig(cpus_per_actor=2), [{"CPU": 3.0}, {"CPU": 3.0}], 2),  # one actor, one node
        (RayConfig(num_gpus_per_actor=1), [{"CPU": 16.0, "GPU": 2.0}], 2),
        (RayConfig(num_gpus_per_actor=0.5, cpus_per_actor=0), [{"GPU": 1.0}], 2),
        (RayConfig(actors=3), [{"CPU": 8.0}], 3),  # given: as given
    ],
)
def test_the_pool_has_one_actor_per_cpu_unless_told(
    cfg: RayConfig, nodes: list[dict[str, float]], want: int
) -> None:
    assert plan_actors(cfg, nodes, None).actors == want


QUIET = {4: 0.20, 2: 0.17, 1: 0.28}
BUSY = {4: 1.20, 2: 0.59, 1: 0.27}


def run(governor: ThreadGovernor, machine: dict[int, float], steps: int) -> list[int]:
    used = []
    for _ in range(steps):
        threads = governor.choose()
        used.append(threads)
        governor.record(threads, machine[threads])
    return used


def test_the_governor_keeps_the_fastest_count_and_follows_the_load() -> None:
    gov = ThreadGovernor(4)
    assert gov.ladder == [4, 2, 1]
    quiet = run(gov, QUIET, 400)
    assert gov.threads == 2
    # Settled: probes are rare (each costs one slower step).
    assert sum(t != 2 for t in quiet[200:]) <= 200 / (8 * gov.probe_every) + 1
    busy = run(gov, BUSY, 60)
    assert gov.threads == 1  # the machine got busy: it moved within a few steps
    assert busy.index(1) < 10
    again = run(gov, QUIET, 400)
    assert gov.threads == 2 and 2 in again[:200]  # and back when it was quiet again


def test_a_fixed_count_or_a_single_core_never_moves() -> None:
    fixed = ThreadGovernor(4, fixed=3)
    assert run(fixed, {3: 1.0}, 50) == [3] * 50
    one = ThreadGovernor(1)
    assert run(one, {1: 1.0}, 50) == [1] * 50


def test_the_governor_sets_torchs_count_for_the_step_only_as_asked() -> None:
    import torch

    before = torch.get_num_threads()
    with torch_threads(1):
        gov = ThreadGovernor(fixed=1)
        with gov.step() as threads:
            assert threads == 1 == torch.get_num_threads()
    assert torch.get_num_threads() == before
