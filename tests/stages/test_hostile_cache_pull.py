"""Damaged entries on the remote: `s2 cache pull` keeps only entries that are byte for byte
what was pushed, says each refused one in one line, and leaves nothing half-fetched.

From a remote of two entries (`<remote>/cache/v1/depth/...`, as `s2 cache push` lays it out)
come more than forty variants: `.npz` and `.json` files cut short or with bytes flipped at
random, and the edits of tests/stages/test_hostile_cache.py (files removed, swapped, made
folders; records edited so that they still parse). Each is a real `s2 cache pull` into an
empty cache in a worker with a time limit.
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

from pipeline.store.cache import FeatureCache
from tests.dvc_repo import dvc
from tests.fuzz import Pool, Tally, cli_job, cut, flip, verdict
from tests.stages.test_cache import imported
from tests.stages.test_hostile_cache import EDITS

pytestmark = pytest.mark.slow  # a model run, then a pull per variant


def test_damaged_remote_entries_are_refused(tmp_path: Path, tiny: Path, fuzz_pool: Pool) -> None:
    src = imported(tmp_path, "src", [0, 2])  # two episodes of 4 frames
    project = tmp_path / "project"
    project.mkdir()
    dvc(project, "init", "--no-scm", "-q")

    def params(name: str, cache: Path) -> Path:
        path = project / f"params-{name}.yaml"
        data = {
            "models": {"dir": str(tiny)},
            "depth": {"batch_size": 2},
            "ray": {"enabled": False, "threads_per_actor": 1, "frames_per_task": 2},
            "cache": {"enabled": True, "dir": str(cache)},
        }
        path.write_text(yaml.safe_dump(data))
        return path

    base = tmp_path / "base"
    first = fuzz_pool.map(
        [cli_job("depth", src, tmp_path / "b.zarr", "--local", "--params", params("b", base))]
    )
    assert [r["rc"] for r in first] == [0], first
    recs = sorted(base.rglob("v1/depth/*/*.json"))
    assert len(recs) == 2
    good = {r.stem: (r.with_suffix(".npz").read_bytes(), json.loads(r.read_text())) for r in recs}
    rel_recs = [r.relative_to(base) for r in recs]
    files = [*rel_recs, *(r.with_suffix(".npz") for r in rel_recs)]
    rng = np.random.default_rng(43)
    variants: list[tuple[str, Path]] = []

    def variant(name: str, damage: Callable[[list[Path]], Any]) -> None:
        remote = tmp_path / "remotes" / name
        shutil.copytree(base / "v1", remote / "cache" / "v1")
        damage([remote / "cache" / r for r in rel_recs])
        variants.append((name, remote))

    for i in range(30):
        rel = files[int(rng.integers(0, len(files)))]
        seed = int(rng.integers(0, 2**31))

        def damage(recs: list[Path], rel: Path = rel, seed: int = seed, i: int = i) -> None:
            f = recs[0].parents[3] / rel
            r = np.random.default_rng(seed)
            f.write_bytes(cut(f.read_bytes(), r) if i < 12 else flip(f.read_bytes(), r))

        variant(f"{'cut' if i < 12 else 'flip'}{i}-{rel.name[:8]}{rel.suffix}", damage)
    for name, edit in EDITS.items():
        variant(name, edit)
    with (project / ".dvc" / "config").open("a") as f:
        for name, remote in variants:
            f.write(f"['remote \"{name}\"']\n    url = {remote}\n")
    caches = [tmp_path / "pulled" / name for name, _ in variants]
    jobs = [
        cli_job("cache", "pull", "--remote", name, "--params", params(name, cache))
        for (name, _), cache in zip(variants, caches, strict=True)
    ]
    results = fuzz_pool.map(jobs)
    tally = Tally("remote cache entries")
    refused_total = 0
    for (name, _), cache, result in zip(variants, caches, results, strict=True):
        kind = verdict(result, None)
        tally.add(name, kind, result)
        if kind != "imported":
            continue
        local = FeatureCache(cache, "depth")
        pulled = local.entries()
        for key in pulled:  # every entry kept is exactly one that was pushed
            rec = json.loads(local.path(key, ".json").read_text())
            if key not in good or local.path(key, ".npz").read_bytes() != good[key][0]:
                tally.not_exact(name, f"kept a damaged .npz {key}")
            elif rec != good[key][1]:
                tally.not_exact(name, f"kept a damaged record {key}")
        said = result["stderr"].count("is damaged")
        refused = int(result["stdout"].split(" refused")[0].rsplit(", ", 1)[-1]) if said else 0
        if said != refused or len(pulled) + refused > 2 or list(local.tmp.iterdir()):
            tally.not_exact(name, f"{len(pulled)} pulled, {said} said, {refused} counted")
        refused_total += refused
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 40
    assert refused_total >= 30  # most variants damage an entry that is listed, and refuse it
