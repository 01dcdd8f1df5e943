"""Damaged feature cache entries: `s2 depth --local` over a cache whose entries were cut,
flipped, removed, swapped or edited either computes the damaged episodes again (saying so in
one line each) or refuses in one line; a store it writes is always the cold run's, byte for
byte, so no damaged entry is ever used.

From one cache of two entries come more than forty variants: `.npz` and `.json` files cut
short or with bytes flipped at random, removed, swapped between the entries, and records
edited so that they still parse (another key, other rows, another dtype or shape, another
sha256, no checksum of their own).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tests.fuzz import Pool, Tally, cli_job, cut, flip, verdict
from tests.stages.test_cache import imported
from tests.trees import tree_bytes

pytestmark = pytest.mark.slow  # a model run per variant


def _edit(which: int, change: Callable[[dict[str, Any]], None]) -> Callable[[list[Path]], None]:
    def run(recs: list[Path]) -> None:
        record = json.loads(recs[which].read_text())
        change(record)
        recs[which].write_text(json.dumps(record))

    return run


def _set(**values: Any) -> Callable[[dict[str, Any]], None]:
    return lambda r: r.update(values)


def _swap(a: Path, b: Path) -> None:
    tmp = a.with_name("swap")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)


def _layout(change: Callable[[list[Any]], None]) -> Callable[[dict[str, Any]], None]:
    def run(r: dict[str, Any]) -> None:
        change(r["parts"][0][0])

    return run


EDITS: dict[str, Callable[[list[Path]], None]] = {
    "npz_removed": lambda recs: recs[0].with_suffix(".npz").unlink(),
    "npz_empty": lambda recs: recs[0].with_suffix(".npz").write_bytes(b""),
    "npz_swapped": lambda recs: _swap(recs[0].with_suffix(".npz"), recs[1].with_suffix(".npz")),
    "records_swapped": lambda recs: _swap(recs[0], recs[1]),
    "npz_is_folder": lambda recs: [
        recs[0].with_suffix(".npz").unlink(),
        recs[0].with_suffix(".npz").mkdir(),
    ],
    "record_is_folder": lambda recs: [recs[0].unlink(), recs[0].mkdir()],
    "record_not_an_object": lambda recs: recs[0].write_text("[1, 2]"),
    "record_empty": lambda recs: recs[0].write_text(""),
    "record_other_key": _edit(0, _set(key="0" * 64)),
    "record_other_frames": _edit(0, _set(frames=3)),
    "record_other_format": _edit(0, _set(format=2)),
    "record_other_sha256": _edit(0, _set(npz_sha256="0" * 64)),
    "record_no_checksum": _edit(0, lambda r: r.pop("record_sha256")),
    "record_parts_empty": _edit(0, _set(parts=[])),
    "record_dtype_changed": _edit(0, _layout(lambda a: a.__setitem__(1, "<f4"))),
    "record_shape_changed": _edit(0, _layout(lambda a: a[2].__setitem__(1, 17))),
    "record_array_renamed": _edit(0, _layout(lambda a: a.__setitem__(0, "other_depth"))),
}


def test_damaged_cache_entries(tmp_path: Path, tiny: Path, fuzz_pool: Pool) -> None:
    src = imported(tmp_path, "src", [0, 2])  # two episodes of 4 frames

    def params(cache: Path | None) -> Path:
        path = (cache or tmp_path / "cold") / "params.yaml"
        path.parent.mkdir(parents=True, exist_ok=True)
        data = {
            "models": {"dir": str(tiny)},
            "depth": {"batch_size": 2},
            "ray": {"enabled": False, "threads_per_actor": 1, "frames_per_task": 2},
            "cache": {"enabled": cache is not None, "dir": str(cache)},
        }
        path.write_text(yaml.safe_dump(data))
        return path

    def depth(out: Path, cache: Path | None) -> dict[str, Any]:
        return cli_job("depth", src, out, "--local", "--params", params(cache))

    base = tmp_path / "base"
    first = fuzz_pool.map([depth(tmp_path / "cold.zarr", None), depth(tmp_path / "b.zarr", base)])
    assert [r["rc"] for r in first] == [0, 0], first
    recs = sorted(base.rglob("v1/depth/*/*.json"))
    assert len(recs) == 2
    files = [*recs, *(r.with_suffix(".npz") for r in recs)]
    rng = np.random.default_rng(41)
    variants: list[tuple[str, Path]] = []

    def variant(name: str, damage: Callable[[list[Path]], Any]) -> None:
        cache = tmp_path / "v" / name / "cache"
        shutil.copytree(base, cache)
        damage([cache / r.relative_to(base) for r in recs])
        variants.append((name, cache))

    for i in range(30):
        rel = files[int(rng.integers(0, len(files)))].relative_to(base)
        seed = int(rng.integers(0, 2**31))

        def damage(recs: list[Path], rel: Path = rel, seed: int = seed, i: int = i) -> None:
            f = recs[0].parents[3] / rel
            r = np.random.default_rng(seed)
            f.write_bytes(cut(f.read_bytes(), r) if i < 12 else flip(f.read_bytes(), r))

        variant(f"{'cut' if i < 12 else 'flip'}{i}-{rel.name[:8]}{rel.suffix}", damage)
    for name, edit in EDITS.items():
        variant(name, edit)
    outs = [tmp_path / "out" / f"{name}.zarr" for name, _ in variants]
    outs[0].parent.mkdir()
    results = fuzz_pool.map([depth(out, c) for out, (_, c) in zip(outs, variants, strict=True)])
    want = tree_bytes(tmp_path / "cold.zarr")
    tally = Tally("feature cache entries")
    said = 0
    for (name, _), out, result in zip(variants, outs, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        if kind == "imported":
            if tree_bytes(out) != want:
                tally.not_exact(name, "the store differs from the cold run's")
            said += result["stderr"].count("is damaged")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 40
    assert said >= len(EDITS) - 2  # the swaps damage two entries, each said once
