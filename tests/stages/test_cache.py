"""The per-episode feature cache of depth@ and segment@: resuming a killed stage, a grown or
shrunk source, what misses, damaged entries, and the frame digests the import records.

Real zarr stores, tiny models, the models in this process (`--local`, `ray.enabled: false`);
every stage run's store is compared byte for byte (every file) with a run that computed every
episode (`--no-cache`), and each run's count of computed episodes is asserted exactly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from pipeline import schema
from pipeline.config import (
    CacheConfig,
    Params,
    depth_stage,
    load_params,
    parse_params,
    segment_stage,
)
from pipeline.features.models.tiny import write_tiny_models
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.cache import cache_dir
from pipeline.stages.common import FAULT_KILL_AFTER
from pipeline.stages.depth import build_depth
from pipeline.stages.report import StageReport
from pipeline.stages.segment import build_masks
from pipeline.stages.segment import pending as segment_pending
from pipeline.store import Store
from pipeline.store.cache import recorded_digests
from pipeline.store.digests import frames_digest
from tests.conftest import REPO, hdf5_source, random_demo, write_robomimic
from tests.dvc_repo import dvc, edit_params, lock_md5, make_dvc_repo, ran

CAM = "agentview_image"
PROMPT = "rice. bowl."
COUNTS = re.compile(r"\((\d+) computed, (\d+) from the feature cache\)")


def write_source(path: Path, seeds: list[int], frames: int = 4) -> Path:
    """Demos `demo_<seed>`, each the same frames whatever else the file holds."""
    demos = {
        f"demo_{s}": random_demo(np.random.default_rng(s), frames + s % 2, size=16) for s in seeds
    }
    return write_robomimic(path, demos)


def imported(root: Path, name: str, seeds: list[int], **storage: object) -> Path:
    src = write_source(root / f"{name}.hdf5", seeds)
    out = root / f"{name}.zarr"
    import_hdf5(hdf5_source(src, cameras=[CAM], storage=storage or {}), out)
    return out


def params(tiny: Path, cache: Path, **sections: dict[str, object]) -> Params:
    data: dict[str, object] = {
        "models": {"dir": str(tiny)},
        "sources": {"s": {"kind": "hdf5", "path": "x.hdf5"}},
        "variants": {"v": {"source": "s", "prompt": PROMPT}},
        "depth": {"batch_size": 2},
        "segment": {"batch_size": 2},
        "ray": {"enabled": False, "threads_per_actor": 1, "frames_per_task": 2},
        "cache": {"dir": str(cache)},
    }
    for name, keys in sections.items():
        base = data.get(name)
        data[name] = {**base, **keys} if isinstance(base, dict) else keys
    return parse_params(data)


def run(stage: str, p: Params, src: Path, out: Path) -> StageReport:
    if stage == "depth":
        return build_depth(depth_stage(p), src, out, force=True)
    return build_masks(segment_stage(p, "v"), src, out, force=True)


def cold(stage: str, p: Params, src: Path, out: Path) -> Path:
    """The store computed whole, without the cache (the reference every run must equal)."""
    off = dataclasses.replace(p, cache=CacheConfig(enabled=False))
    report = run(stage, off, src, out)
    assert report.cached is None and report.computed == report.episodes
    return out


def files(store: Path) -> dict[str, bytes]:
    found = sorted(p for p in store.rglob("*") if p.is_file())
    return {p.relative_to(store).as_posix(): p.read_bytes() for p in found}


def assert_same_store(a: Path, b: Path) -> None:
    fa, fb = files(a), files(b)
    assert sorted(fa) == sorted(fb)
    assert [k for k in fa if fa[k] != fb[k]] == []


def entries(cache: Path) -> list[Path]:
    return sorted(cache.rglob("v1/*/*/*.json"))


def test_import_records_the_digest_of_each_episodes_frames(tmp_path: Path) -> None:
    store = Store(imported(tmp_path, "a", [0, 1, 2]))
    rec = recorded_digests(store, CAM)
    assert rec is not None and len(rec) == 3
    want = [frames_digest([store.read_rows(CAM, store.episode_slice(i))]) for i in range(3)]
    assert rec == want and len(set(rec)) == 3
    assert store.read(f"{schema.FRAMES_DIGEST_PREFIX}{CAM}").shape == (3,)
    # Lossy frames decode to other bytes than were written: nothing is recorded for them.
    lossy = Store(imported(tmp_path, "b", [0, 1, 2], images="h264"))
    assert recorded_digests(lossy, CAM) is None


@pytest.mark.parametrize("stage", ["depth", "segment"])
@pytest.mark.slow
def test_a_stage_killed_mid_way_resumes_and_equals_a_cold_run(
    stage: str, tiny: Path, tmp_path: Path
) -> None:
    """SIGKILL once 3 of 7 episodes are kept; the re-run computes exactly the other 4."""
    src = imported(tmp_path, "src", list(range(7)))
    cache = tmp_path / "cache"
    p = params(tiny, cache)
    (tmp_path / "params.yaml").write_text(
        yaml.safe_dump(
            {
                "models": {"dir": str(tiny)},
                "depth": {"batch_size": 2},
                "segment": {"batch_size": 2},
                "ray": {"enabled": False, "threads_per_actor": 1, "frames_per_task": 2},
                "cache": {"dir": str(cache)},
            }
        )
    )
    out = tmp_path / "out.zarr"
    extra = ["--prompt", PROMPT, "--name", "v"] if stage == "segment" else []
    cmd = [sys.executable, "-m", "pipeline.cli", stage, str(src), str(out), "--local"]
    cmd += ["--params", str(tmp_path / "params.yaml"), *extra]
    env = {**os.environ, "PYTHONPATH": str(REPO), FAULT_KILL_AFTER: "3"}
    killed = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert not out.exists() and len(entries(cache)) == 3
    env.pop(FAULT_KILL_AFTER)
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert COUNTS.search(again.stdout).groups() == ("4", "3")  # type: ignore[union-attr]
    assert "4 of 7 episodes to compute, 3 from the feature cache" in again.stderr
    assert not list((cache / "tmp").iterdir())  # the killed entry's partial file is swept
    assert_same_store(out, cold(stage, p, src, tmp_path / "cold.zarr"))


@pytest.mark.parametrize("stage", ["depth", "segment"])
@pytest.mark.slow
def test_a_grown_source_computes_only_its_new_episodes(
    stage: str, tiny: Path, tmp_path: Path
) -> None:
    """Episodes 0-5, then 0-2, 4-7 (one removed, two added): 2 computed, 5 from the cache."""
    p = params(tiny, tmp_path / "cache")
    first = run(stage, p, imported(tmp_path, "a", list(range(6))), tmp_path / "a_out.zarr")
    assert (first.computed, first.cached) == (6, 0)
    grown = imported(tmp_path, "b", [0, 1, 2, 4, 5, 6, 7])
    report = run(stage, p, grown, tmp_path / "b_out.zarr")
    assert (report.computed, report.cached, report.episodes) == (2, 5, 7)
    assert_same_store(tmp_path / "b_out.zarr", cold(stage, p, grown, tmp_path / "cold.zarr"))
    if stage == "segment":  # the status `s2 variant list` prints: nothing left to compute
        assert segment_pending(segment_stage(p, "v"), grown) == (0, 7)


@pytest.mark.slow
def test_what_changes_a_result_misses_and_what_does_not_hits(tiny: Path, tmp_path: Path) -> None:
    src = imported(tmp_path, "src", [0, 1, 2])
    cache = tmp_path / "cache"
    base = params(tiny, cache)

    def computed(stage: str, p: Params) -> int:
        report = run(stage, p, src, tmp_path / "out.zarr")
        assert report.cached is not None
        return report.computed

    assert computed("depth", base) == 3
    assert computed("depth", params(tiny, cache, depth={"batch_size": 2, "low": 0.05})) == 3
    assert computed("depth", params(tiny, cache, ray={"threads_per_actor": 2})) == 3
    other = tmp_path / "other_models"
    write_tiny_models(other, seed=1)
    assert computed("depth", params(tiny, cache, models={"dir": str(other)})) == 3
    # Where and how it runs is not in the key: no stage lists ray.* or cache.* either.
    assert computed("depth", params(tiny, cache, ray={"frames_per_task": 7})) == 0
    assert computed("depth", base) == 0
    assert computed("segment", base) == 3
    reprompted = params(tiny, cache, variants={"v": {"source": "s", "prompt": "rice. spoon."}})
    assert computed("segment", reprompted) == 3
    assert computed("segment", params(tiny, cache, segment={"box_threshold": 0.5})) == 3
    assert computed("segment", base) == 0  # the prompt set back: every episode from the cache
    assert_same_store(tmp_path / "out.zarr", cold("segment", base, src, tmp_path / "cold.zarr"))
    assert len(entries(cache)) == 4 * 3 + 3 * 3


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))


DAMAGE = {
    "npz_flipped": lambda npz, rec, other: _flip(npz),
    "npz_cut": lambda npz, rec, other: npz.write_bytes(npz.read_bytes()[:100]),
    "npz_removed": lambda npz, rec, other: npz.unlink(),
    "npz_of_another_episode": lambda npz, rec, other: shutil.copy(other[0], npz),
    "record_not_json": lambda npz, rec, other: rec.write_text("{not json"),
    "record_of_another_key": lambda npz, rec, other: shutil.copy(other[1], rec),
    "record_frames_changed": lambda npz, rec, other: rec.write_text(
        rec.read_text().replace('"frames": 4', '"frames": 3', 1)
    ),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_a_damaged_entry_is_said_and_computed_again_never_used(
    damage: str, tiny: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    src = imported(tmp_path, "src", [0, 2, 4])  # three episodes of 4 frames
    cache = tmp_path / "cache"
    p = params(tiny, cache)
    run("depth", p, src, tmp_path / "first.zarr")
    recs = entries(cache)
    rec, other = recs[0], recs[1]
    DAMAGE[damage](rec.with_suffix(".npz"), rec, (other.with_suffix(".npz"), other))
    with caplog.at_level(logging.WARNING, logger="pipeline.store.cache"):
        report = run("depth", p, src, tmp_path / "again.zarr")
    said = [r.getMessage() for r in caplog.records if r.name == "pipeline.store.cache"]
    assert len(said) == 1 and str(cache) in said[0] and "computing it again" in said[0]
    assert (report.computed, report.cached) == (1, 2)
    assert_same_store(tmp_path / "again.zarr", tmp_path / "first.zarr")
    caplog.clear()
    report = run("depth", p, src, tmp_path / "third.zarr")  # the entry was written again
    assert (report.computed, report.cached) == (0, 3)
    assert not [r for r in caplog.records if r.name == "pipeline.store.cache"]


def test_a_store_without_recorded_digests_is_hashed_from_its_frames(
    tiny: Path, tmp_path: Path
) -> None:
    src = imported(tmp_path, "src", [0, 1, 2], images="h264")
    p = params(tiny, tmp_path / "cache")
    assert run("depth", p, src, tmp_path / "a.zarr").computed == 3
    assert run("depth", p, src, tmp_path / "b.zarr").computed == 0
    assert_same_store(tmp_path / "a.zarr", tmp_path / "b.zarr")


def test_an_unwritable_cache_is_said_once_and_the_stage_goes_on(
    tiny: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    src = imported(tmp_path, "src", [0, 1])
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    p = params(tiny, blocker / "cache")
    with caplog.at_level(logging.WARNING, logger="pipeline.store.cache"):
        report = run("depth", p, src, tmp_path / "a.zarr")
    said = [r.getMessage() for r in caplog.records if r.name == "pipeline.store.cache"]
    assert len(said) == 1 and "cannot write" in said[0] and report.computed == 2
    assert_same_store(tmp_path / "a.zarr", cold("depth", p, src, tmp_path / "cold.zarr"))


def test_the_default_cache_is_s2s_own_cache_folder(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("S2_CACHE_DIR", "/somewhere/s2")
    assert cache_dir(Params().cache) == Path("/somewhere/s2/features")
    monkeypatch.delenv("S2_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", "/xdg")
    assert cache_dir(Params().cache) == Path("/xdg/s2-pipeline/features")


REPO_PARAMS = """\
models:
  dir: weights
  detector: {{id: IDEA-Research/grounding-dino-tiny, revision: main}}
  segmenter: {{id: facebook/sam2.1-hiera-tiny, revision: main}}
  depth: {{id: depth-anything/Depth-Anything-V2-Small-hf, revision: main}}
sources:
  rice: {{kind: hdf5, path: data/raw/rice.hdf5, cameras: [{cam}]}}
depth: {{batch_size: 2}}
segment: {{batch_size: 2}}
variants:
  rice: {{source: rice, prompt: "rice. bowl."}}
ray: {{enabled: false, threads_per_actor: 1, frames_per_task: 2}}
cache: {{dir: {cache}}}
experiments: {{}}
exports: {{}}
"""


def _project(root: Path, tiny: Path, seeds: list[int]) -> Path:
    repo = make_dvc_repo(root, REPO_PARAMS.format(cam=CAM, cache=root.parent / "cache"))
    shutil.copytree(tiny, repo / "weights")
    (repo / "data/raw").mkdir(parents=True)
    write_source(repo / "data/raw/rice.hdf5", seeds)
    return repo


@pytest.mark.slow
def test_variant_list_says_what_each_model_stage_would_compute(
    tiny: Path, tmp_path: Path, run_cli: Any
) -> None:
    repo = _project(tmp_path / "repo", tiny, [0, 1, 2])
    params_file = repo / "params.yaml"
    rc, out, _ = run_cli("variant", "list", "--params", params_file)
    assert rc == 0 and "depth@rice: its imported store is not built yet" in out
    src = repo / "data/imported/rice.zarr"
    src.parent.mkdir(parents=True)
    import_hdf5(hdf5_source(repo / "data/raw/rice.hdf5", cameras=[CAM]), src)
    rc, out, _ = run_cli("variant", "list", "--params", params_file)
    assert "depth@rice: 3 of 3 episodes to compute" in out
    assert "segment@rice: 3 of 3 episodes to compute" in out
    with contextlib.chdir(repo):  # params' paths are the project's
        build_depth(depth_stage(load_params(params_file)), src, tmp_path / "d.zarr")
    rc, out, _ = run_cli("variant", "list", "--params", params_file, "--json")
    counts = json.loads(out)[0]["to_compute"]
    assert (counts["depth@rice"]["todo"], counts["depth@rice"]["total"]) == (0, 3)
    assert counts["segment@rice"]["todo"] == 3


@pytest.mark.slow  # dvc repro of four stages, twice, and a forced re-run
def test_dvc_repro_of_a_grown_source_computes_the_new_episodes_only(
    tiny: Path, tmp_path: Path
) -> None:
    """Under DVC: the import changes, so depth@, segment@ and assemble@ run, and the model
    stages compute only the new episode; forced cold re-runs give the same dvc.lock md5s."""
    repo = _project(tmp_path / "repo", tiny, [0, 1, 2])
    stages = {"import@rice", "depth@rice", "segment@rice", "assemble@rice"}
    assert ran(dvc(repo, "repro")) == {"check", *stages}  # check: its first run
    write_source(repo / "data/raw/rice.hdf5", [0, 1, 2, 3])
    res = dvc(repo, "repro")
    assert ran(res) == stages
    assert res.stdout.count("4 episodes, ") >= 3
    assert res.stdout.count("(1 computed, 3 from the feature cache)") == 2
    grown = lock_md5(repo)
    edit_params(repo, {"cache.enabled": False})  # no stage lists cache.*: only the check runs
    assert ran(dvc(repo, "repro")) == {"check"}
    res = dvc(repo, "repro", "-f", "--single-item", "depth@rice", "segment@rice")
    assert "from the feature cache" not in res.stdout
    assert lock_md5(repo) == grown


@pytest.mark.slow  # a Ray cluster
def test_a_ray_stage_killed_from_outside_resumes(tiny: Path, tmp_path: Path, ray_head: Any) -> None:
    """segment@ on Ray, the driver's whole process group SIGKILLed once 3 of 12 episodes are
    kept: the re-run (on Ray) computes only what was not kept, and equals a local cold run."""
    src = imported(tmp_path, "src", list(range(12)))
    cache = tmp_path / "cache"
    p = params(tiny, cache, ray={"enabled": True, "actors": 1})
    (tmp_path / "params.yaml").write_text(
        yaml.safe_dump(
            {
                "models": {"dir": str(tiny)},
                "segment": {"batch_size": 2},
                "ray": {"actors": 1, "threads_per_actor": 1, "frames_per_task": 2},
                "cache": {"dir": str(cache)},
            }
        )
    )
    out = tmp_path / "out.zarr"
    cmd = [sys.executable, "-m", "pipeline.cli", "segment", str(src), str(out)]
    cmd += ["--params", str(tmp_path / "params.yaml"), "--prompt", PROMPT, "--name", "v"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "RAY_ADDRESS": ray_head.address}
    proc = subprocess.Popen(
        cmd,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 300
    while time.time() < deadline and len(entries(cache)) < 3 and proc.poll() is None:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = len(entries(cache))
    assert 3 <= kept < 12 and not out.exists()
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert COUNTS.search(again.stdout).groups() == (str(12 - kept), str(kept))  # type: ignore[union-attr]
    local = dataclasses.replace(p, ray=dataclasses.replace(p.ray, enabled=False))
    assert_same_store(out, cold("segment", local, src, tmp_path / "cold.zarr"))
