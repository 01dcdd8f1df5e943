"""`s2 cache push` / `pull` / `prune` against a real DVC project and its remote: a local folder
and a real S3 endpoint (moto's server on 127.0.0.1), through DVC's own filesystem layer.

One teammate computes, pushes; another pulls into an empty cache and then computes nothing,
the stores byte for byte the first one's; a second push or pull copies nothing; a damaged
remote entry is refused by its checksum in one line and the rest still arrive; prune keeps
exactly what the project's stages name."""

from __future__ import annotations

import hashlib
import logging
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from pipeline.config import depth_stage, load_params, segment_stage
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages import cache_sync
from pipeline.stages.depth import build_depth
from pipeline.stages.segment import build_masks
from pipeline.store.cache import FeatureCache
from tests.conftest import hdf5_source
from tests.dvc_repo import dvc, run
from tests.ray_cluster import free_port
from tests.trees import tree_digest

CAM = "robot0_eye_in_hand_image"
KEYS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing"}


@pytest.fixture(scope="module")
def s3_url() -> Iterator[str]:
    """moto's S3 server on 127.0.0.1 with a bucket `team`; stopped by its pid."""
    import boto3

    port = free_port()
    server = Path(sys.executable).parent / "moto_server"
    proc = subprocess.Popen(
        [str(server), "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 30
        while True:
            try:
                client = boto3.client(
                    "s3",
                    endpoint_url=url,
                    region_name="us-east-1",
                    aws_access_key_id="testing",
                    aws_secret_access_key="testing",
                )
                client.create_bucket(Bucket="team")
                break
            except Exception:
                if time.time() > deadline:
                    raise
                time.sleep(0.2)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _project(root: Path, tiny: Path, imported: Path, remote: str, endpoint: str | None) -> Path:
    """A DVC project whose dvc.yaml has one depth@ and one segment@ stage reading `imported`."""
    root.mkdir(parents=True)
    run(root, "git", "init", "-q")
    dvc(root, "init", "-q")
    dvc(root, "config", "core.analytics", "false")
    dvc(root, "remote", "add", "-d", "team", remote)
    if endpoint is not None:
        dvc(root, "remote", "modify", "team", "endpointurl", endpoint)
        for key, value in (("access_key_id", "testing"), ("secret_access_key", "testing")):
            dvc(root, "remote", "modify", "--local", "team", key, value)
    params = {
        "models": {"dir": str(tiny)},
        "sources": {"rice": {"kind": "hdf5", "path": "x.hdf5"}},
        "variants": {"rice": {"source": "rice", "prompt": "rice. bowl."}},
        "ray": {"enabled": False, "frames_per_task": 4},
        "cache": {"enabled": True, "dir": "cache-a"},
        "experiments": {},
    }
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    # Named depth@rice and segment@rice, as the project's stages are (`model_stage_inputs`).
    text = yaml.safe_dump(
        {
            "stages": {
                g: {
                    "foreach": ["rice"],
                    "do": {
                        "cmd": "python stages/" + g + ".py ${item} --imported "
                        f"{imported} --out out/{g}-${{item}}.zarr",
                        "deps": [str(imported)],
                        "outs": [f"out/{g}-${{item}}.zarr"],
                    },
                }
                for g in ("depth", "segment")
            }
        }
    )
    (root / "dvc.yaml").write_text(text)
    (root / "out").mkdir()
    return root


def _files(cache: Path) -> dict[str, str]:
    return {
        str(f.relative_to(cache)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted((cache / "v1").rglob("*"))
        if f.is_file()
    }


def _build(project: Path, cache: str, tag: str) -> tuple[int, int]:
    """depth@ and segment@ on the project's store with params.yaml but `cache` as cache.dir;
    the episodes that came from the cache (depth, segment)."""
    text = (project / "params.yaml").read_text()
    (project / f"params-{tag}.yaml").write_text(text.replace("cache-a", cache))
    params = load_params(project / f"params-{tag}.yaml")
    imported = next(iter(_inputs(project).values()))
    rd = build_depth(depth_stage(params), imported, project / f"out/{tag}-depth.zarr", force=True)
    out = project / f"out/{tag}-mask.zarr"
    rs = build_masks(segment_stage(params, "rice"), imported, out, force=True)
    return rd.cached, rs.cached


def _inputs(project: Path) -> dict[str, Path]:
    from pipeline.stages.status import model_stage_inputs

    return model_stage_inputs(project)


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sync")
    write_sample_hdf5(root / "s.hdf5", instance="rice", demos=3, seed=6, frames=5)
    import_hdf5(hdf5_source(root / "s.hdf5", cameras=[CAM]), root / "s.zarr")
    return root / "s.zarr"


@pytest.mark.parametrize("where", ["local", pytest.param("s3", marks=pytest.mark.slow)])
@pytest.mark.slow
def test_push_pull_share_entries_and_refuse_damage(
    where: str,
    tmp_path: Path,
    tiny: Path,
    imported: Path,
    request: pytest.FixtureRequest,
    run_cli,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    if where == "s3":
        endpoint = request.getfixturevalue("s3_url")
        remote, bucket_root = f"s3://team/{tmp_path.name}", None
        for k, v in KEYS.items():
            monkeypatch.setenv(k, v)
    else:
        endpoint, bucket_root = None, tmp_path / "remote"
        remote = str(bucket_root)
    project = _project(tmp_path / "p", tiny, imported, remote, endpoint)
    monkeypatch.chdir(project)
    assert _build(project, "cache-a", "a") == (0, 0)  # computed: 3 depth + 3 mask entries
    a = _files(project / "cache-a")
    assert len(a) == 12

    rc, out, err = run_cli("cache", "push")
    assert rc == 0, err
    assert out.startswith("6 entries pushed to ") and "0 already there" in out
    rc, out, _ = run_cli("cache", "push")
    assert rc == 0 and out.startswith("0 entries pushed") and "6 already there" in out

    # A teammate's empty cache: pull, then the stages compute nothing, the same bytes.
    (project / "params.yaml").write_text(
        (project / "params.yaml").read_text().replace("cache-a", "cache-b")
    )
    rc, out, _ = run_cli("cache", "pull")
    assert rc == 0 and out.startswith("6 entries pulled from ") and "0 already there" in out
    assert _files(project / "cache-b") == a
    assert _build(project, "cache-b", "b") == (3, 3)
    for kind in ("depth", "mask"):
        assert tree_digest(project / f"out/b-{kind}.zarr") == tree_digest(
            project / f"out/a-{kind}.zarr"
        )
    rc, out, _ = run_cli("cache", "pull")
    assert rc == 0 and out.startswith("0 entries pulled") and "6 already there" in out

    # A damaged remote entry: one flipped byte in one .npz. Refused in one line, the rest kept.
    rem = cache_sync.open_remote(project, None)
    key = sorted(rem.keys("depth"))[0]
    path = rem.path("depth", key, ".npz")
    data = bytearray(rem.fs.read_bytes(path))
    data[len(data) // 2] ^= 0xFF
    rem.fs.pipe_file(path, bytes(data))
    (project / "params.yaml").write_text(
        (project / "params.yaml").read_text().replace("cache-b", "cache-c")
    )
    with caplog.at_level(logging.WARNING):
        rc, out, err = run_cli("cache", "pull")
    assert rc == 0 and out.startswith("5 entries pulled") and "1 refused (damaged)" in out
    said = [r.getMessage() for r in caplog.records if "damaged" in r.getMessage()]
    assert len(said) == 1 and key in said[0] and "sha256 is not the recorded one" in said[0]
    assert "\n" not in said[0]
    c = FeatureCache(project / "cache-c", "depth")
    assert key not in c.entries() and len(c.entries()) == 2
    assert not list((project / "cache-c" / "tmp").iterdir())  # nothing half-fetched left
    if bucket_root is not None:  # DVC's own objects stay where they are: cache/ is apart
        assert sorted(p.name for p in bucket_root.iterdir()) == ["cache"]


@pytest.mark.slow
def test_prune_keeps_what_the_stages_name(
    tmp_path: Path, tiny: Path, imported: Path, run_cli, monkeypatch: pytest.MonkeyPatch
) -> None:
    project = _project(tmp_path / "p", tiny, imported, str(tmp_path / "remote"), None)
    monkeypatch.chdir(project)
    _build(project, "cache-a", "a")
    # Another prompt's masks: entries no stage of the project names now.
    text = (project / "params.yaml").read_text()
    (project / "params.yaml").write_text(text.replace("rice. bowl.", "rice. spoon."))
    _build(project, "cache-a", "other")
    (project / "params.yaml").write_text(text)
    before = _files(project / "cache-a")
    assert len(before) == 18  # 3 depth, 3 + 3 mask entries
    rc, out, _ = run_cli("cache", "prune")
    assert rc == 0 and out.strip() == "removed 3 feature cache entries no stage names, kept 6"
    assert _build(project, "cache-a", "again") == (3, 3)  # what the stages use is all there
    assert len(_files(project / "cache-a")) == 12


@pytest.mark.slow
def test_without_a_remote_or_a_built_store_is_one_line(
    tmp_path: Path, tiny: Path, imported: Path, run_cli, monkeypatch: pytest.MonkeyPatch
) -> None:
    project = _project(tmp_path / "p", tiny, imported, str(tmp_path / "remote"), None)
    monkeypatch.chdir(project)
    dvc(project, "remote", "remove", "team")
    for action in ("push", "pull"):
        rc, out, err = run_cli("cache", action)
        assert rc == 2 and out == ""
        assert err.startswith(f"s2: error: {project}: no DVC remote to use (")
        assert err.count("\n") == 1 and "dvc remote add -d NAME URL" in err
    text = (project / "dvc.yaml").read_text().replace(str(imported), str(tmp_path / "none.zarr"))
    (project / "dvc.yaml").write_text(text)
    rc, out, err = run_cli("cache", "prune")
    assert rc == 2 and err.count("\n") == 1 and "is not built" in err and "depth@rice" in err


@pytest.mark.slow
def test_a_damaged_local_entry_is_not_pushed(
    tmp_path: Path,
    tiny: Path,
    imported: Path,
    run_cli,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    project = _project(tmp_path / "p", tiny, imported, str(tmp_path / "remote"), None)
    monkeypatch.chdir(project)
    _build(project, "cache-a", "a")
    cache = FeatureCache(project / "cache-a", "mask")
    key = cache.entries()[1]
    npz = cache.path(key, ".npz")
    data = bytearray(npz.read_bytes())
    data[100] ^= 0x01
    npz.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        rc, out, _ = run_cli("cache", "push")
    assert rc == 0 and out.startswith("5 entries pushed") and "1 refused (damaged)" in out
    said = [r.getMessage() for r in caplog.records if "damaged" in r.getMessage()]
    assert len(said) == 1 and f"{key}.npz is damaged" in said[0] and "not pushed" in said[0]
    remote = cache_sync.open_remote(project, None)
    assert key not in remote.keys("mask") and len(remote.keys("mask")) == 2
