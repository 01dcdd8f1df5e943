"""Hostile stores through `s2 view --save`: a damaged store is refused in one line with nothing
written, a store that reads is recorded (never a traceback, never a partial recording left).

Two families, each run as real `s2` commands in the fuzz workers (tests/fuzz.py): the metadata
edits of tests/store/test_hostile_store.py on an imported store, and a mask store whose
detections hold values a detector never writes (counts past K or below 0, labels past the
prompt's classes, NaN / infinite / inverted boxes, NaN scores), generated from a seed and
re-recorded in the store's file record so that the reader opens them.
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

from pipeline import schema
from pipeline.store import manifest
from tests.exports.conftest import build_gt_dataset
from tests.fuzz import Pool, Tally, cli_job, verdict
from tests.store.test_hostile_store import EDITS, _store

pytest.importorskip("rerun", reason="rerun-sdk is not installed (the `view` extra)")

CAM = "robot0_eye_in_hand_image"


def _run(fuzz_pool: Pool, family: str, variants: list[tuple[str, Path]], minimum: int) -> Tally:
    jobs = [cli_job("view", path, "--save", path.parent / "v.rrd") for _, path in variants]
    results = fuzz_pool.map(jobs)
    tally = Tally(family)
    for (name, path), result in zip(variants, results, strict=True):
        kind = verdict(result, path.parent / "v.rrd")
        if kind == "imported" and not (path.parent / "v.rrd").is_file():
            kind = "no recording"
        tally.add(name, kind, result)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= minimum
    return tally


@pytest.mark.slow  # 45 s2 commands on what `Store` already refuses for every reader (about 6 s)
def test_damaged_store_metadata(tmp_path: Path, fuzz_pool: Pool) -> None:
    base = _store(tmp_path)
    variants = [("original", base)]
    for name, edit in EDITS.items():
        copy = tmp_path / "v" / name / "s.zarr"
        shutil.copytree(base, copy)
        edit(copy)
        variants.append((name, copy))
    tally = _run(fuzz_pool, "view store metadata", variants, 40)
    assert tally.counts["exact imports"] >= 1  # the original, at least, is recorded


def _rewrite(store: Path, values: dict[str, np.ndarray]) -> None:
    """New values in existing arrays, and the file record that a reader checks at open."""
    group = zarr.open_group(store, mode="r+")
    for name, v in values.items():
        arr = group[f"data/{name}"]
        assert isinstance(arr, zarr.Array)
        arr[...] = v.astype(arr.dtype)
    meta_path = store / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"][schema.ATTR_FILES] = manifest.record(store)
    meta_path.write_text(json.dumps(meta))


def _detection_variants(rng: np.random.Generator, det: dict[str, np.ndarray]) -> list[Any]:
    t, k = det["labels"].shape
    out: list[tuple[str, dict[str, np.ndarray]]] = []
    for i in range(8):
        count = rng.integers(-5, 2 * k + 6, t).astype(np.int32)
        out.append((f"count{i}", {"count": count}))
    for i in range(6):
        labels = rng.integers(-3, 6, (t, k)).astype(np.int16)
        out.append((f"labels{i}", {"labels": labels}))
    specials = [np.nan, np.inf, -np.inf, -1e6, 1e9, 0.0]
    for i in range(8):
        boxes = det["boxes"].astype(np.float32).copy()
        pick = rng.random(boxes.shape) < 0.3
        boxes[pick] = rng.choice(specials, int(pick.sum()))
        if i % 2:
            boxes = boxes[..., [2, 3, 0, 1]]  # inverted: x1 < x0
        out.append((f"boxes{i}", {"boxes": boxes}))
    for i in range(3):
        scores = det["scores"].astype(np.float32).copy()
        scores[rng.random(scores.shape) < 0.5] = rng.choice([np.nan, -np.inf, 7.0])
        out.append((f"scores{i}", {"scores": scores}))
    return out


@pytest.mark.slow
def test_hostile_detections(tmp_path: Path, fuzz_pool: Pool) -> None:
    root = tmp_path / "src"
    root.mkdir()
    build_gt_dataset(root, demos=2, frames=6, size=32)
    mask = root / "mask.zarr"
    group = zarr.open_group(mask, mode="r")
    keys = schema.detection_keys(CAM)
    det = {n: np.asarray(group[f"data/{k}"][...]) for n, k in keys.items()}  # type: ignore[index]
    rng = np.random.default_rng(57)
    variants: list[tuple[str, Path]] = []
    make: list[tuple[str, Callable[[Path], None]]] = []
    for name, values in _detection_variants(rng, det):
        renamed = {keys[n]: v for n, v in values.items()}
        make.append((name, lambda s, r=renamed: _rewrite(s, r)))
    for name, mutate in make:
        copy = tmp_path / "v" / name / "mask.zarr"  # its RGB: the imported store it names
        shutil.copytree(mask, copy)
        mutate(copy)
        variants.append((name, copy))
    tally = _run(fuzz_pool, "view detections", variants, 20)
    assert tally.counts["exact imports"] + tally.counts["clean refusals"] == len(variants)
