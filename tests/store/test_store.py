"""Store writer and reader: round trips through zarr itself, atomic commit, refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipeline import schema
from pipeline.config import StorageConfig
from pipeline.errors import StoreError
from pipeline.store import Store, StoreWriter


def _write(
    path: Path, episodes: list[int], *, force: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(len(episodes))
    total = sum(episodes)
    img = rng.integers(0, 256, (total, 6, 5, 3), dtype=np.uint8)
    vec = rng.normal(size=(total, 4)).astype(np.float32)
    # JPEG-XL, one frame a chunk: shards of a few frames (the default, auto, may choose 16-32)
    jxl = StorageConfig(images="jpegxl")
    with StoreWriter(path, "imported", force=force, storage=jxl) as w:
        w.add_array("cam", (6, 5, 3), np.uint8)
        w.add_array("action", (4,), np.float32)
        start = 0
        for n in episodes:
            for a in range(start, start + n, 3):  # ragged appends across shard edges
                b = min(a + 3, start + n)
                w.append("cam", img[a:b])
                w.append("action", vec[a:b])
            w.end_episode()
            start += n
        w.set_meta(schema.EPISODE_NAME, np.array([f"ep{i}" for i in range(len(episodes))]))
        w.commit(schema.provenance(params={}, source={}, note="test"))
    return img, vec


def test_round_trip_across_shards(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(schema, "SHARD_BYTES", 6 * 5 * 3 * 4)  # 4 frames a shard
    monkeypatch.setattr(schema, "VECTOR_CHUNK_ROWS", 3)
    img, vec = _write(tmp_path / "s.zarr", [5, 7, 2])
    store = Store(tmp_path / "s.zarr")
    # Read through plain zarr too: the hand-written shards are standard zarr v3.
    raw = zarr.open_group(tmp_path / "s.zarr", mode="r")
    np.testing.assert_array_equal(raw["data/cam"][:], img)
    np.testing.assert_array_equal(store.array("action")[:], vec)
    np.testing.assert_array_equal(store.array("cam")[6:11], img[6:11])
    assert store.array("cam").chunks == (1, 6, 5, 3) and store.array("cam").shards == (4, 6, 5, 3)
    assert store.array("action").chunks == (3, 4)
    np.testing.assert_array_equal(store.episode_ends, [5, 12, 14])
    assert store.episode_slice(1) == slice(5, 12)
    assert store.episode_names == ["ep0", "ep1", "ep2"]
    assert store.attrs["note"] == "test" and store.attrs["producer"]["name"] == "s2-pipeline"
    assert (store.n_episodes, store.n_frames) == (3, 14)
    files = sorted(p.name for p in (tmp_path / "s.zarr" / "data" / "cam" / "c").iterdir())
    assert files == ["0", "1", "2", "3"]  # ceil(14 / 4) shard files, nothing per frame


def test_failure_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "x.zarr"
    with pytest.raises(RuntimeError), StoreWriter(out, "imported") as w:
        w.add_array("action", (2,), np.float32)
        w.append("action", np.zeros((3, 2), np.float32))
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_force_replaces_and_refuses_without(tmp_path: Path) -> None:
    out = tmp_path / "x.zarr"
    _write(out, [2])
    with pytest.raises(StoreError, match="already exists; pass --force"):
        StoreWriter(out, "imported")
    _write(out, [3, 3], force=True)
    assert Store(out).n_frames == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.zarr"]


def test_unequal_arrays_and_empty_episode_refused(tmp_path: Path) -> None:
    with StoreWriter(tmp_path / "y.zarr", "imported") as w:
        w.add_array("action", (2,), np.float32)
        w.add_array("state", (1,), np.float32)
        w.append("action", np.zeros((3, 2), np.float32))
        with pytest.raises(StoreError, match="differ in length"):
            w.end_episode()
        w.append("state", np.zeros((3, 1), np.float32))
        w.end_episode()
        with pytest.raises(StoreError, match="has no frames"):
            w.end_episode()


def test_empty_first_episode_refused(tmp_path: Path) -> None:
    with StoreWriter(tmp_path / "z.zarr", "imported") as w:
        w.add_array("action", (2,), np.float32)
        with pytest.raises(StoreError, match="episode 0 has no frames"):
            w.end_episode()


def _patch_attr(path: Path, key: str, value: object) -> None:
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"][key] = value
    (path / "zarr.json").write_text(json.dumps(meta))


def test_reader_refuses_unknown_kind_and_version(tmp_path: Path) -> None:
    out = tmp_path / "k.zarr"
    _write(out, [2])
    with pytest.raises(StoreError, match="is a 'imported' store; expected a 'mask' store"):
        Store(out, kind="mask")
    _patch_attr(out, "schema_version", 7)
    with pytest.raises(StoreError, match=r"schema_version 7 \(this s2-pipeline reads version 1\)"):
        Store(out)
    _patch_attr(out, "schema", "pointcloud")
    with pytest.raises(StoreError, match="kind 'pointcloud' \\(expected one of imported, depth"):
        Store(out)
    with pytest.raises(StoreError, match="not a zarr store"):
        Store(tmp_path / "nothing.zarr")


def test_layout_rules() -> None:
    img = schema.layout_for((480, 640, 3), np.dtype(np.uint8))
    assert img.chunk_rows == 1 and img.shard_rows == schema.SHARD_BYTES // (480 * 640 * 3)
    vec = schema.layout_for((7,), np.dtype(np.float32))
    assert vec.chunk_rows == schema.VECTOR_CHUNK_ROWS and vec.shard_rows % vec.chunk_rows == 0
    huge = schema.layout_for((4000, 4000, 3), np.dtype(np.uint8))
    assert huge.shard_rows == 1


def test_rows_outside_an_episode_and_stale_leftovers(tmp_path: Path) -> None:
    out = tmp_path / "z.zarr"
    (tmp_path / ".z.zarr.old-dead").mkdir()  # a kill between commit's two renames
    (tmp_path / ".z.zarr.partial-dead").mkdir()  # a killed writer
    with (
        pytest.raises(StoreError, match="rows after the last end_episode"),
        StoreWriter(out, "imported") as w,
    ):
        w.add_array("action", (2,), np.float32)
        w.append("action", np.zeros((3, 2), np.float32))
        w.end_episode()
        w.append("action", np.zeros((1, 2), np.float32))
        w.commit(schema.provenance(params={}, source={}))
    assert list(tmp_path.iterdir()) == []
