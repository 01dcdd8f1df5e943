"""A two-node Ray cluster whose worker node cannot see the driver's data folder.

The head holds no CPU, so every actor runs on the second node; that node's daemons, and so the
workers they start, live in a mount namespace of their own with an empty tmpfs over the data
folder (`RayCluster.add_node(hide=...)`): the imported store's path is there, and empty, as on
a node that does not share the driver's disk. Reading from the store there fails (the first
test shows it does), so the stores the other tests compare byte for byte with a one-node run
can only have been computed from frames the driver shipped.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from pipeline.config import Hdf5SourceConfig, depth_stage, parse_params, segment_stage
from pipeline.errors import StoreError
from pipeline.features.models.tiny import write_tiny_models
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.depth import build_depth
from pipeline.stages.segment import build_masks
from tests.ray_cluster import RayCluster, can_hide
from tests.trees import tree_digest

pytestmark = pytest.mark.slow  # a Ray cluster of two nodes

CAM = "robot0_eye_in_hand_image"


def params(models: Path, **ray: Any) -> Any:
    return parse_params(
        {
            "models": {"dir": str(models)},
            "sources": {"s": {"kind": "hdf5", "path": "x.hdf5"}},
            "variants": {"s": {"source": "s", "prompt": "rice. bowl."}},
            "ray": {"threads_per_actor": 1, "frames_per_task": 4, **ray},
            "cache": {"enabled": False},
        }
    )


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Path]]:
    if not can_hide():
        pytest.skip("needs a mount namespace (root or CAP_SYS_ADMIN) to hide the data folder")
    root = tmp_path_factory.mktemp("noshare")
    data, models, out = root / "data", root / "models", root / "out"
    for d in (data, out):
        d.mkdir()
    write_sample_hdf5(data / "s.hdf5", instance="rice", demos=2, seed=4, frames=7)
    import_hdf5(Hdf5SourceConfig("hdf5", str(data / "s.hdf5"), cameras=[CAM]), data / "s.zarr")
    write_tiny_models(models)  # weights are on every node (or in its Hugging Face cache)
    one = params(models, enabled=False)  # the one-node reference, in this process
    build_depth(depth_stage(one), data / "s.zarr", out / "depth-one.zarr")
    build_masks(segment_stage(one, "s"), data / "s.zarr", out / "mask-one.zarr")
    cluster = RayCluster(head_cpus=0, head_gpus=0)
    try:
        cluster.add_node(cpus=2, gpus=0, hide=data)
        assert cluster.nodes() == 2
        yield {"data": data, "models": models, "out": out, "address": Path(cluster.address)}
    finally:
        cluster.stop()


@pytest.fixture
def on_cluster(world: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    monkeypatch.setenv("RAY_ADDRESS", str(world["address"]))
    return world


def test_the_worker_node_cannot_read_the_store(on_cluster: dict[str, Path]) -> None:
    """`frames_from: store` makes the actors open the store's path: on this node it is empty."""
    w = on_cluster
    cfg = depth_stage(params(w["models"], frames_from="store", actors=1))
    with pytest.raises(StoreError, match=r"s\.zarr: not a zarr store \(it does not exist\)"):
        build_depth(cfg, w["data"] / "s.zarr", w["out"] / "depth-store.zarr")
    assert not (w["out"] / "depth-store.zarr").exists()


def test_auto_ships_the_frames_and_the_stores_equal_a_one_node_run(
    on_cluster: dict[str, Path], caplog: pytest.LogCaptureFixture
) -> None:
    w = on_cluster
    p = params(w["models"], actors=2)  # frames_from: auto, the default
    assert p.ray.frames_from == "auto"
    with caplog.at_level(logging.INFO, logger="pipeline"):
        build_depth(depth_stage(p), w["data"] / "s.zarr", w["out"] / "depth.zarr")
        build_masks(segment_stage(p, "s"), w["data"] / "s.zarr", w["out"] / "mask.zarr")
    said = [r.getMessage() for r in caplog.records if "cannot read" in r.getMessage()]
    assert len(said) == 2 and "1 of 1 node(s) cannot read" in said[0]
    assert tree_digest(w["out"] / "depth.zarr") == tree_digest(w["out"] / "depth-one.zarr")
    assert tree_digest(w["out"] / "mask.zarr") == tree_digest(w["out"] / "mask-one.zarr")


def test_a_worker_lost_while_shipping_is_replaced(
    on_cluster: dict[str, Path], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The actor that takes item 1 dies hard once: Ray restarts it, the item is redone with
    the frames the driver still holds, and the store is the same bytes."""
    w = on_cluster
    monkeypatch.setenv("S2_FAULT_KILL_ITEM", "1")
    monkeypatch.setenv("S2_FAULT_DIR", str(tmp_path))
    cfg = depth_stage(params(w["models"], frames_from="driver", actors=1))
    build_depth(cfg, w["data"] / "s.zarr", w["out"] / "depth-killed.zarr")
    assert (tmp_path / "killed-1").exists()  # the fault did happen, on the worker node
    assert tree_digest(w["out"] / "depth-killed.zarr") == tree_digest(w["out"] / "depth-one.zarr")


def test_auto_reads_the_store_where_every_node_can(
    world: dict[str, Path], ray_head: RayCluster, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On the test run's own cluster, whose node sees the data folder, the probe finds the
    store, so the actors read it themselves (nothing shipped), to the same bytes. (Not a second
    two-node cluster: beside this module's and the run's own, a third one on 2 cores starves
    Ray's gRPC threads, a load of hundreds.)"""
    from pipeline.execution.ray_executor import RayExecutor
    from pipeline.stages.tasks import DepthTask

    monkeypatch.setenv("RAY_ADDRESS", ray_head.address)
    cfg = depth_stage(params(world["models"], actors=1))
    task = DepthTask(str(world["data"] / "s.zarr"), (CAM,), cfg.models, cfg.depth)
    with RayExecutor(cfg.ray) as ex:
        assert ex.plan is not None and ex._frames_from(task, ex.plan) == "store"
    build_depth(cfg, world["data"] / "s.zarr", world["out"] / "depth-shared.zarr")
    assert tree_digest(world["out"] / "depth-shared.zarr") == tree_digest(
        world["out"] / "depth-one.zarr"
    )
