"""Damaged stores: `s2 inspect --verify` (which opens the store with `Store` and reads every
chunk) either reads exactly what zarr itself reads or refuses in one line with exit status 2.

From one imported store come more than a hundred variants: shard files with bytes flipped,
cut short or deleted; zarr.json files (root and arrays) cut or flipped; root attributes
edited (kind, version, cameras); array metadata edited (shape, dtype); and meta arrays
rewritten with values a store must not hold (episode ends that do not increase, end past the
arrays or are not integers; names of the wrong length; filter keys naming missing episodes).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr

from pipeline.sources.hdf5 import import_hdf5
from tests.conftest import hdf5_source
from tests.fuzz import Pool, Tally, call_job, cli_job, cut, flip, verdict
from tests.sources.test_hostile_hdf5 import _base


def _json_edit(rel: str, edit: Callable[[dict[str, Any]], None]) -> Callable[[Path], None]:
    def run(store: Path) -> None:
        path = store / rel / "zarr.json"
        meta = json.loads(path.read_text())
        edit(meta)
        path.write_text(json.dumps(meta))

    return run


def _attrs(**changes: Any) -> Callable[[Path], None]:
    def edit(meta: dict[str, Any]) -> None:
        for k, v in changes.items():
            if v is _DELETE:
                meta["attributes"].pop(k, None)
            else:
                meta["attributes"][k] = v

    return _json_edit("", edit)


_DELETE = object()


def _meta_array(name: str, values: np.ndarray | None) -> Callable[[Path], None]:
    def run(store: Path) -> None:
        group = zarr.open_group(store, mode="r+")
        del group[name]
        if values is not None:
            group.create_array(name, data=values, chunks=values.shape or (1,))

    return run


def _shape(rel: str, fn: Callable[[list[int]], list[int]]) -> Callable[[Path], None]:
    return _json_edit(rel, lambda m: m.__setitem__("shape", fn(m["shape"])))


EDITS: dict[str, Callable[[Path], None]] = {
    "kind_unknown": _attrs(schema="pointcloud"),
    "kind_missing": _attrs(schema=_DELETE),
    "version_2": _attrs(schema_version=2),
    "version_text": _attrs(schema_version="1"),
    "cameras_not_list": _attrs(cameras=5),
    "cameras_unknown": _attrs(cameras=["nope_image"]),
    "cameras_nested": _attrs(cameras=[["a"]]),
    "producer_missing": _attrs(producer=_DELETE),
    "attributes_not_dict": _json_edit("", lambda m: m.__setitem__("attributes", [1, 2])),
    "root_not_group": _json_edit("", lambda m: m.__setitem__("node_type", "array")),
    "root_format_2": _json_edit("", lambda m: m.__setitem__("zarr_format", 2)),
    "action_rows_more": _shape("data/action", lambda s: [s[0] + 1, *s[1:]]),
    "action_rows_fewer": _shape("data/action", lambda s: [s[0] - 2, *s[1:]]),
    "camera_rows_zero": _shape("data/agentview_image", lambda s: [0, *s[1:]]),
    "camera_wider": _shape("data/agentview_image", lambda s: [s[0], s[1], s[2] + 1, s[3]]),
    "action_scalar": _shape("data/action", lambda s: []),
    "action_dtype_int8": _json_edit("data/action", lambda m: m.__setitem__("data_type", "int8")),
    "action_dtype_bogus": _json_edit("data/action", lambda m: m.__setitem__("data_type", "float7")),
    "action_no_codecs": _json_edit("data/action", lambda m: m.__setitem__("codecs", [])),
    "action_chunk_zero": _json_edit(
        "data/action", lambda m: m["chunk_grid"]["configuration"].__setitem__("chunk_shape", [0, 7])
    ),
    "ends_decreasing": _meta_array("meta/episode_ends", np.array([5, 3, 15], np.int64)),
    "ends_repeated": _meta_array("meta/episode_ends", np.array([5, 5, 15], np.int64)),
    "ends_zero_first": _meta_array("meta/episode_ends", np.array([0, 9, 15], np.int64)),
    "ends_negative": _meta_array("meta/episode_ends", np.array([-1, 9, 15], np.int64)),
    "ends_past_arrays": _meta_array("meta/episode_ends", np.array([5, 9, 40], np.int64)),
    "ends_short_of_arrays": _meta_array("meta/episode_ends", np.array([5, 9], np.int64)),
    "ends_float": _meta_array("meta/episode_ends", np.array([5.0, 9.0, 15.0])),
    "ends_2d": _meta_array("meta/episode_ends", np.array([[5, 9, 15]], np.int64)),
    "ends_empty": _meta_array("meta/episode_ends", np.zeros(0, np.int64)),
    "ends_missing": _meta_array("meta/episode_ends", None),
    "names_short": _meta_array("meta/episode_name", np.array(["a", "b"])),
    "names_2d": _meta_array("meta/episode_name", np.array([["a", "b", "c"]])),
    "filter_out_of_range": _meta_array("meta/filter/train", np.array([0, 7], np.int64)),
    "filter_negative": _meta_array("meta/filter/train", np.array([-1], np.int64)),
    "filter_float": _meta_array("meta/filter/train", np.array([0.5])),
    "filter_2d": _meta_array("meta/filter/train", np.array([[0, 1]], np.int64)),
    "action_deleted": lambda s: shutil.rmtree(s / "data" / "action"),
    "data_deleted": lambda s: shutil.rmtree(s / "data"),
    "meta_deleted": lambda s: shutil.rmtree(s / "meta"),
    "root_json_deleted": lambda s: (s / "zarr.json").unlink(),
    "action_json_deleted": lambda s: (s / "data" / "action" / "zarr.json").unlink(),
    "action_is_file": lambda s: [
        shutil.rmtree(s / "data" / "action"),
        (s / "data" / "action").write_text("x"),
    ],
    "arrays_swapped": lambda s: [
        (s / "data" / "eef_pos").rename(s / "data" / "tmp"),
        (s / "data" / "object").rename(s / "data" / "eef_pos"),
        (s / "data" / "tmp").rename(s / "data" / "object"),
    ],
    "stray_file": lambda s: (s / "data" / "notes.txt").write_text("hello"),
}


def _store(tmp: Path) -> Path:
    src = _base(tmp / "base.hdf5", compression=None)
    out = tmp / "base.zarr"
    import_hdf5(hdf5_source(src), out)
    return out


def _files(store: Path, kind: str) -> list[Path]:
    every = sorted(p for p in store.rglob("*") if p.is_file())
    return [p for p in every if (p.name == "zarr.json") == (kind == "json")]


@pytest.mark.parametrize("part", ["shards", "metadata"])
@pytest.mark.slow
def test_damaged_stores(tmp_path: Path, fuzz_pool: Pool, part: str) -> None:
    base = _store(tmp_path)
    rng = np.random.default_rng(31 if part == "shards" else 32)
    variants: list[tuple[str, Path]] = [("original", base)]

    def variant(name: str, mutate: Callable[[Path], Any]) -> None:
        copy = tmp_path / "v" / name / "s.zarr"
        shutil.copytree(base, copy)
        mutate(copy)
        variants.append((name, copy))

    files = _files(base, "shard" if part == "shards" else "json")
    n_cut, n_flip = (15, 35) if part == "shards" else (12, 18)
    for i in range(n_cut + n_flip):
        rel = files[int(rng.integers(0, len(files)))].relative_to(base)
        seed = int(rng.integers(0, 2**31))

        def damage(store: Path, rel: Path = rel, seed: int = seed, i: int = i) -> None:
            f, r = store / rel, np.random.default_rng(seed)
            f.write_bytes(cut(f.read_bytes(), r) if i < n_cut else flip(f.read_bytes(), r))

        variant(f"{'cut' if i < n_cut else 'flip'}{i}-{str(rel).replace('/', '.')}", damage)
    if part == "shards":
        for i, f in enumerate(files[:: max(1, len(files) // 6)]):
            rel = f.relative_to(base)
            variant(f"deleted{i}-{rel}".replace("/", "."), lambda s, r=rel: (s / r).unlink())
    else:
        for name, edit in EDITS.items():
            variant(name, edit)
    results = fuzz_pool.map(
        [cli_job("inspect", path, "--verify", "--json") for _, path in variants]
    )
    tally = Tally(f"store {part}")
    readable = []
    for (name, path), result in zip(variants, results, strict=True):
        kind = verdict(result, None)
        tally.add(name, kind, result)
        if kind == "imported":
            readable.append((name, path))
    checks = fuzz_pool.map([call_job("store_consistent", p) for _, p in readable])
    for (name, _), check in zip(readable, checks, strict=True):
        if check.get("traceback") or not check["value"]["equal"]:
            tally.not_exact(name, (check.get("traceback") or check["value"]["why"])[-300:])
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 50
