"""Ray requests the cluster cannot meet are refused before submitting, in one line with the
figures; the actors' start is bounded, an autoscaler's included. Never a wait without end.

One real cluster for the module: a head with 1 CPU, no GPU and 2 GiB of Ray memory, listening
on 127.0.0.1 alone, stopped by pid. Generated variants of the impossible-request class (GPU
counts, CPU counts, memory, fractions Ray does not take, mixes, values out of range) and a few
requests that fit run `check_cluster` in fuzz workers connected to it (a hang is a verdict);
a few run as the real `s2 depth`. Then the cluster is made busy (the actors cannot start within
`ray.start_timeout_s`), and given an autoscaler's node groups (a node type that fits is waited
for, boundedly; one that fits no type is refused at once).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from pipeline.execution.resources import AUTO_LIMIT
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from tests.conftest import hdf5_source
from tests.fuzz import WORK_TIMEOUT, Pool, Tally, call_job, cli_job, verdict
from tests.ray_cluster import RayCluster

pytestmark = pytest.mark.slow  # a Ray cluster

GIB = 2**30
NODE = {"CPU": 1.0, "GPU": 0.0, "memory": 2.0}  # the head: CPUs, GPUs, GiB of memory
KEY = {"CPU": "cpus_per_actor", "GPU": "num_gpus_per_actor", "memory": "memory_gib_per_actor"}
RANGE = {"CPU": (0, 1024), "GPU": (0, 1024), "memory": (0, 65536)}


@pytest.fixture(scope="module")
def cluster() -> Iterator[RayCluster]:
    c = RayCluster(head_cpus=1, head_gpus=0, memory=2 * GIB, local_only=True)
    try:
        yield c
    finally:
        c.stop()


@pytest.fixture(scope="module")
def pools(
    cluster: RayCluster, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[Pool, Pool]]:
    """Workers that keep a Ray session (library checks), and workers that run `s2` commands
    (each starts and shuts down its own session, as the command does)."""
    root = tmp_path_factory.mktemp("rayfuzz")
    env = {**os.environ, **cluster.driver_env(), "TQDM_DISABLE": "1"}
    env["S2_CACHE_DIR"] = str(root / "cache")
    checks = Pool(2, env, root)
    (root / "cli").mkdir()
    commands = Pool(1, env, root / "cli")
    try:
        yield checks, commands
    finally:
        checks.close()
        commands.close()


def _variants() -> dict[str, dict[str, Any]]:
    """`ray` sections, impossible on the head (most) or fitting it (a few controls)."""
    rng = np.random.default_rng(21)
    out: dict[str, dict[str, Any]] = {}
    for i, g in enumerate([1, 2, 8, 0.5, 0.25, 0.0001, *rng.integers(3, 1024, 2).tolist()]):
        out[f"gpus{i}"] = {"num_gpus_per_actor": g}
    for i, c in enumerate([1.0001, 1.5, 2, 16, 1024, *np.round(rng.uniform(1.01, 64, 3), 4)]):
        out[f"cpus{i}"] = {"cpus_per_actor": float(c)}
    for i, m in enumerate([2.01, 3, 64, 65536, *np.round(rng.uniform(2.5, 1000, 2), 2)]):
        out[f"memory{i}"] = {"memory_gib_per_actor": float(m)}
    fractions = [
        {"num_gpus_per_actor": 1.5},
        {"num_gpus_per_actor": 2.25},
        {"cpus_per_actor": 0.00001},
        {"cpus_per_actor": 0.00015},
        {"num_gpus_per_actor": 0.00005},
        {"cpus_per_actor": 1.00005},
    ]
    out |= {f"fraction{i}": v for i, v in enumerate(fractions)}
    mixes = [
        {"cpus_per_actor": 2, "num_gpus_per_actor": 1},
        {"cpus_per_actor": 0.5, "memory_gib_per_actor": 3, "actors": 2},
        {"num_gpus_per_actor": 0.5, "memory_gib_per_actor": 1, "actors": 4},
    ]
    out |= {f"mix{i}": v for i, v in enumerate(mixes)}
    ranges = [
        {"cpus_per_actor": -1},
        {"num_gpus_per_actor": 1025},
        {"memory_gib_per_actor": 1e9},
        {"num_gpus_per_actor": float("inf")},
    ]
    out |= {f"range{i}": v for i, v in enumerate(ranges)}
    fits = [
        {},
        {"cpus_per_actor": 0.5, "actors": 2},
        {"cpus_per_actor": 1, "actors": 3},
        {"memory_gib_per_actor": 0.75, "cpus_per_actor": 0.25, "actors": 4},
        {"cpus_per_actor": 0, "actors": 5},
        {"cpus_per_actor": 0.3333, "actors": 8},
    ]
    out |= {f"fits{i}": v for i, v in enumerate(fits)}
    return out


def _expected(section: dict[str, Any]) -> tuple[set[str], int]:
    """The keys a refusal may name (empty: it fits) and, when it fits, the actors to start:
    worked out from the head's figures, not from the code under test."""
    want = {
        "CPU": float(section.get("cpus_per_actor", 1.0)),
        "GPU": float(section.get("num_gpus_per_actor", 0)),
        "memory": float(section.get("memory_gib_per_actor", 0)),
    }
    bad = {KEY[n] for n, v in want.items() if not RANGE[n][0] <= v <= RANGE[n][1]}
    if bad:
        return bad, 0
    steps = {
        KEY[n] for n in ("CPU", "GPU") if not math.isclose(want[n] * 1e4, round(want[n] * 1e4))
    }
    if want["GPU"] > 1 and not want["GPU"].is_integer():
        steps.add(KEY["GPU"])
    if steps:
        return steps, 0
    short = {KEY[n] for n, v in want.items() if v > NODE[n] + 1e-9}
    if short:
        return short, 0
    actors = int(section.get("actors", AUTO_LIMIT))  # left out: as many as the node holds
    held = min([actors] + [math.floor(NODE[n] / v + 1e-9) for n, v in want.items() if v > 0])
    return set(), held


def _judge(tally: Tally, name: str, section: dict[str, Any], result: dict[str, Any]) -> None:
    keys, actors = _expected(section)
    if result.get("hang") or result.get("traceback"):
        tally.add(name, "hang" if result.get("hang") else "traceback", result)
        return
    value = result["value"]
    if keys:
        message = value.get("refused") or ""
        named = any(f"ray.{k}" in message for k in keys)
        clean = bool(message) and "\n" not in message and len(message) < 600 and named
        tally.add(name, "refused" if clean else "bad exit", {"stderr": message or str(value)})
        return
    ok = value.get("actors") == actors and value.get("waits") is False
    ok = ok and (value.get("note") is None) == (actors == int(section.get("actors", actors)))
    tally.add(name, "imported" if ok else "bad exit", {"stderr": str(value)})


def test_impossible_requests_are_refused_with_the_figures(
    pools: tuple[Pool, Pool],
) -> None:
    checks, _ = pools
    variants = _variants()
    results = checks.map([call_job("ray_plan", v) for v in variants.values()])
    tally = Tally("ray")
    for (name, section), result in zip(variants.items(), results, strict=True):
        _judge(tally, name, section, result)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 30 and tally.counts["exact imports"] == 6
    # The figures, as the user reads them.
    by_name = dict(zip(variants, results, strict=True))
    gpus = by_name["gpus1"]["value"]["refused"]
    assert gpus.startswith("Ray: each actor asks for 2 GPUs (ray.num_gpus_per_actor); the ")
    assert "largest node has 0 GPUs (nodes: 1 x [1 CPU, 0 GPUs, 2 GiB memory])" in gpus
    assert "set ray.num_gpus_per_actor: 0 to run on CPUs" in gpus
    cpus = by_name["cpus3"]["value"]["refused"]
    assert "asks for 16 CPUs (ray.cpus_per_actor); the cluster's largest node has 1 CPU" in cpus
    assert "set ray.cpus_per_actor to at most 1," in cpus
    memory = by_name["memory2"]["value"]["refused"]
    assert "asks for 64 GiB memory (ray.memory_gib_per_actor)" in memory
    assert "has 2 GiB memory" in memory and "at most 2," in memory
    assert "steps of 0.0001" in by_name["fraction2"]["value"]["refused"]
    assert "whole number" in by_name["fraction0"]["value"]["refused"]
    assert (
        "ray.cpus_per_actor is -1.0; it must be between 0.0 and 1024.0"
        in by_name["range0"]["value"]["refused"]
    )
    shrunk = by_name["fits2"]["value"]
    assert shrunk["actors"] == 1
    assert shrunk["note"].startswith("Ray: ray.actors is 3 but the cluster's nodes hold 1 actor ")


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("raystore")
    src = write_sample_hdf5(root / "s.hdf5", demos=1, seed=1, frames=4)
    out = root / "imported.zarr"
    import_hdf5(hdf5_source(src, cameras=["robot0_eye_in_hand_image"]), out)
    return out


def _depth(
    tmp: Path, name: str, ray: dict[str, Any], imported: Path, tiny: Path
) -> tuple[dict[str, Any], Path]:
    params = tmp / f"{name}.yaml"
    params.write_text(yaml.safe_dump({"ray": {"enabled": True, **ray}}))
    out = tmp / name / "depth.zarr"
    out.parent.mkdir()
    # --no-cache: an earlier variant's episodes in the pool's cache would skip Ray altogether
    job = cli_job("depth", imported, out, "--params", params, "--models-dir", tiny, "--no-cache")
    return job, out


def test_s2_depth_refuses_before_writing(
    pools: tuple[Pool, Pool], imported: Path, tiny: Path, tmp_path: Path
) -> None:
    _, commands = pools
    runs = {
        "gpus": {"num_gpus_per_actor": 2},
        "cpus": {"cpus_per_actor": 3},
        "memory": {"memory_gib_per_actor": 100},
        "fraction": {"num_gpus_per_actor": 1.5},
        "fits": {"cpus_per_actor": 1, "actors": 2},
    }
    jobs = {n: _depth(tmp_path, n, r, imported, tiny) for n, r in runs.items()}
    results = commands.map([job for job, _ in jobs.values()], timeout=WORK_TIMEOUT)
    tally = Tally("ray")
    for (name, (_, out)), result in zip(jobs.items(), results, strict=True):
        kind = verdict(result, out)
        tally.add(f"s2 depth {name}", kind, result)
        assert kind == ("imported" if name == "fits" else "refused"), result
    tally.record()
    last = {n: r["stderr"].strip().splitlines()[-1] for n, r in zip(jobs, results, strict=True)}
    assert last["gpus"].startswith("s2: error: Ray: each actor asks for 2 GPUs")
    assert "ray.memory_gib_per_actor" in last["memory"]
    assert "WARNING: Ray: ray.actors is 2 but the cluster's nodes hold 1" in results[-1]["stderr"]
    assert (jobs["fits"][1] / "zarr.json").is_file()


def test_busy_cluster_start_is_bounded(
    pools: tuple[Pool, Pool], imported: Path, tiny: Path, tmp_path: Path
) -> None:
    """The request fits the node, but other work holds its CPU: no wait past the bound."""
    checks, commands = pools
    held = checks.map([call_job("ray_hold", 1)])[0]
    try:
        assert held["value"]["free"].get("CPU", 0) == 0, held
        job, out = _depth(tmp_path, "busy", {"start_timeout_s": 5}, imported, tiny)
        result = commands.map([job], timeout=WORK_TIMEOUT)[0]
    finally:
        checks.map([call_job("ray_hold", 0)])
    kind = verdict(result, out)
    tally = Tally("ray")
    tally.add("busy cluster", kind, result)
    tally.record()
    assert kind == "refused", result
    assert result["seconds"] < 300  # the 5 s bound ended the wait, not the default 600 s
    line = result["stderr"].strip().splitlines()[-1]
    assert "1 actor (1 CPU each) did not start and load the model within 5 s" in line
    assert "(ray.start_timeout_s); the cluster has [0 CPUs, 0 GPUs," in line


def test_autoscaler_node_types(
    pools: tuple[Pool, Pool], imported: Path, tiny: Path, tmp_path: Path
) -> None:
    """With the node groups an autoscaler publishes: a request that fits one of its node types
    waits (boundedly, with a message); one that fits none is refused at once, naming them."""
    checks, commands = pools
    groups = [
        {"name": "head", "resources": {"CPU": 1}, "min_count": 0, "max_count": 0},
        {
            "name": "gpu-worker",
            "resources": {"CPU": 8, "GPU": 1, "memory": 32 * GIB},
            "min_count": 0,
            "max_count": 4,
        },
    ]
    sections = {
        "fits_type": {"num_gpus_per_actor": 1},
        "more_actors": {"cpus_per_actor": 1, "actors": 3},
        "no_type": {"num_gpus_per_actor": 2},
        "no_type_memory": {"memory_gib_per_actor": 64},
    }
    assert checks.map([call_job("ray_autoscaler", groups)])[0]["value"]["published"]
    try:
        results = checks.map([call_job("ray_plan", s) for s in sections.values()])
        job, out = _depth(
            tmp_path, "scale", {"num_gpus_per_actor": 1, "start_timeout_s": 4}, imported, tiny
        )
        run = commands.map([job], timeout=WORK_TIMEOUT)[0]
    finally:
        checks.map([call_job("ray_autoscaler", None)])
    got = {n: r["value"] for n, r in zip(sections, results, strict=True)}
    tally = Tally("ray")
    for name, value in got.items():
        refused = "refused" in value
        tally.add(f"autoscaler {name}", "refused" if refused else "imported", {"stderr": ""})
    assert got["fits_type"]["waits"] and got["fits_type"]["actors"] == 1
    assert (
        "the autoscaler can add a node that can (gpu-worker [8 CPUs, 1 GPU, 32 GiB"
        in (got["fits_type"]["note"])
    )
    assert "waiting up to 600 s (ray.start_timeout_s)" in got["fits_type"]["note"]
    assert got["more_actors"] == {
        "actors": 3,
        "waits": True,
        "note": "Ray: the nodes hold 1 of the 3 actors (ray.actors) now; waiting up to 600 s "
        "for the autoscaler to add nodes",
    }
    assert got["no_type"]["refused"].endswith(
        "; nor can the autoscaler add one (its node types: gpu-worker [8 CPUs, 1 GPU, 32 GiB "
        "memory])"
    )
    assert "asks for 64 GiB memory" in got["no_type_memory"]["refused"]
    kind = verdict(run, out)
    tally.add("autoscaler s2 depth", kind, run)
    tally.record()
    assert kind == "refused", run
    lines = run["stderr"].strip().splitlines()
    assert any(
        x.startswith("WARNING: Ray: no node can hold an actor now (1 CPU and 1 GPU each)")
        for x in lines
    )
    assert lines[-1].startswith(
        "s2: error: Ray: no node for the actors (1 CPU and 1 GPU each) joined within 4 s"
    )
