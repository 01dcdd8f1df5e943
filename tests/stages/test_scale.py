"""Many short episodes (#22's growth goal): work items pack whole consecutive episodes, which
changes neither a batch nor a byte, and a store's file count follows its arrays, not its
episodes.

Real zarr stores, tiny models, the models in this process; stores compared file by file.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import AssembleStage, CacheConfig, assemble_stage
from pipeline.execution import WorkItem, plan_items
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.assemble import build_dataset
from pipeline.store import Store
from tests.conftest import hdf5_source, random_demo, write_robomimic
from tests.stages.test_cache import CAM, assert_same_store, files, params, run

pytestmark = pytest.mark.slow  # a thousand-episode store and packed work items: 50 s on 2 cores

# Lengths 1..7 with batch 2: whole short episodes packed, odd tails, and (at 2 frames per
# task) episodes cut into items of one batch.
LENGTHS = [1, 3, 2, 7, 1, 1, 4, 5, 2, 6, 3, 1]


def short_source(root: Path, name: str, episodes: int) -> Path:
    demos = {
        f"demo_{i}": random_demo(np.random.default_rng(i), LENGTHS[i % len(LENGTHS)], size=16)
        for i in range(episodes)
    }
    out = root / f"{name}.zarr"
    import_hdf5(hdf5_source(write_robomimic(root / f"{name}.hdf5", demos), cameras=[CAM]), out)
    return out


def test_items_pack_whole_short_episodes_and_cut_long_ones_at_batches(tmp_path: Path) -> None:
    store = Store(short_source(tmp_path, "s", 12))
    items = plan_items(store, 6, 2)
    assert [(i.episode, i.frames, len(i.pieces())) for i in items] == [
        (0, 6, 3),  # 1 + 3 + 2
        (3, 6, 1),  # 7 frames, cut at 6 (three batches of 2)
        (3, 1, 1),
        (4, 6, 3),  # 1 + 1 + 4
        (7, 5, 1),  # 5 + 2 > 6
        (8, 2, 1),  # 2 + 6 > 6
        (9, 6, 1),
        (10, 4, 2),  # 3 + 1
    ]
    for item in items:  # each piece is one episode's frames, or batches from its start
        for episode, rows in item.pieces():
            sl = store.episode_slice(episode)
            start = item.start + rows.start
            assert sl.start <= start < item.start + rows.stop <= sl.stop
            assert (start - sl.start) % 2 == 0
    covered = [f for i in items for f in range(i.start, i.stop)]
    assert covered == list(range(store.n_frames))
    assert plan_items(store, 6, 2, [0, 1, 4, 5]) == [
        WorkItem(0, 0, 4, (1,)),  # 0 and 1: 2 is left out
        WorkItem(4, 13, 15, (14,)),
    ]
    assert all(len(i.pieces()) == 1 for i in plan_items(store, 6, 2, pack=False))


def test_packed_items_write_the_bytes_of_unpacked_ones(tiny: Path, tmp_path: Path) -> None:
    """depth@ and segment@ over 48 short episodes: packed into items of up to 64 frames, or
    cut at one batch (2 frames per task, nothing packed), cached or not: the same files."""
    src = short_source(tmp_path, "s", 48)
    store = Store(src)
    assert len(plan_items(store, 64, 2)) < store.n_episodes // 4
    for stage in ("depth", "segment"):
        cut = params(tiny, tmp_path / "cache_cut", ray={"frames_per_task": 2})
        packed = params(tiny, tmp_path / "cache_packed", ray={"frames_per_task": 64})
        off = dataclasses.replace(cut, cache=CacheConfig(enabled=False))
        ref = tmp_path / f"{stage}_cut.zarr"
        run(stage, off, src, ref)
        got = run(stage, packed, src, tmp_path / f"{stage}_packed.zarr")
        assert got.computed == 48
        assert_same_store(ref, tmp_path / f"{stage}_packed.zarr")
        # The entries a packed run kept serve an unpacked run, and the other way round.
        again = run(stage, dataclasses.replace(packed, cache=cut.cache), src, tmp_path / "a.zarr")
        assert (again.computed, again.cached) == (48, 0)
        assert_same_store(ref, tmp_path / "a.zarr")
        back = run(stage, cut, src, tmp_path / "b.zarr")
        assert (back.computed, back.cached) == (0, 48)
        assert_same_store(ref, tmp_path / "b.zarr")


def test_a_many_episode_store_is_a_handful_of_files(tiny: Path, tmp_path: Path) -> None:
    """Import, depth, masks and dataset of 6 and of 240 short episodes: the same files (a
    store's file count follows its arrays and shards, never its episodes)."""
    counts = {}
    for n in (6, 240):
        src = short_source(tmp_path, f"s{n}", n)
        p = params(tiny, tmp_path / "cache", ray={"frames_per_task": 64})
        run("depth", p, src, tmp_path / f"d{n}.zarr")
        run("segment", p, src, tmp_path / f"m{n}.zarr")
        cfg: AssembleStage = assemble_stage(p, "v")
        stores = [src, *(tmp_path / f"{k}{n}.zarr" for k in "dma")]
        build_dataset(cfg, *stores)
        counts[n] = [sorted(files(s)) for s in stores]
        for s in stores:
            assert (Store(s).n_episodes, Store(s).n_frames) == (n, Store(src).n_frames)
    assert counts[6] == counts[240]
    assert [len(f) for f in counts[240]] == [len(f) for f in counts[6]]
    # Two files an array (its zarr.json and one shard); the dataset's most: five statistics
    # of each low-dim array (`meta/stats/<array>/*`).
    assert max(len(f) for f in counts[240]) <= 64
