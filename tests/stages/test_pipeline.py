"""The variant pipeline in a real git + DVC repository, on a real Ray cluster, with tiny models.

One repository for the module, changed step by step as a user would: full repro, no-op repro,
re-prompting, the run-cache, a new variant, depth and segment settings, model folders, a new
source, a worker killed mid-stage, a stage killed outright, a two-node cluster, and sharing the
results through a local and an S3 remote. Each step asserts exactly which stages ran and that
the stores hold the same bytes as an undisturbed run (DVC's md5 of each output in dvc.lock).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pipeline import schema
from pipeline.features.models.tiny import write_tiny_models
from pipeline.samples.bags import write_sample_bags
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.store import Store
from tests.dvc_repo import dvc, edit_params, lock_md5, make_dvc_repo, ran
from tests.ray_cluster import RayCluster, free_port

pytestmark = pytest.mark.slow  # a Ray cluster and dvc repro of every stage

PARAMS = """\
# Test pipeline: two sample recordings, two prompts.
models:
  dir: weights   # tiny smoke models
  detector: {id: IDEA-Research/grounding-dino-tiny, revision: main}
  segmenter: {id: facebook/sam2.1-hiera-tiny, revision: main}
  depth: {id: depth-anything/Depth-Anything-V2-Small-hf, revision: main}
sources:
  rice: {kind: hdf5, path: data/raw/rice.hdf5, cameras: [robot0_eye_in_hand_image]}
  cereal: {kind: hdf5, path: data/raw/cereal.hdf5, cameras: [robot0_eye_in_hand_image]}
depth: {normalize: frame, batch_size: 8}
segment: {box_threshold: 0.35, text_threshold: 0.25, batch_size: 8}
variants:               # a variant = a source seen through a prompt
  rice: {source: rice, prompt: "rice. bowl."}
  cereal: {source: cereal, prompt: "cereal. bowl."}
ray: {enabled: true, address: null, actors: 1, frames_per_task: 6}
experiments: {}         # dvc.yaml's train@/evaluate@ iterate over it: present, even if empty
exports: {}             # and export@ over this one
"""
ALL = {
    *(f"{s}@{n}" for s in ("import", "depth") for n in ("rice", "cereal")),
    *(f"{s}@{n}" for s in ("segment", "assemble") for n in ("rice", "cereal")),
}


@pytest.fixture(scope="module")
def ray_env(ray_head: RayCluster) -> dict[str, str]:
    return {"RAY_ADDRESS": ray_head.address}


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = make_dvc_repo(tmp_path_factory.mktemp("pipeline"), PARAMS)
    write_sample_hdf5(root / "data/raw/rice.hdf5", instance="rice", demos=2, seed=1, frames=8)
    write_sample_hdf5(root / "data/raw/cereal.hdf5", instance="cereal", demos=2, seed=2, frames=8)
    write_tiny_models(root / "weights")
    return root


def test_full_repro_then_nothing(repo: Path, ray_env: dict[str, str]) -> None:
    res = dvc(repo, "repro", env=ray_env)
    assert ran(res) == {"check", *ALL}  # params.yaml checked first (test_check_stage.py)
    imported = Store(repo / "data/imported/rice.zarr", "imported")
    depth = Store(repo / "data/features/rice/depth.zarr", "depth")
    mask = Store(repo / "data/features/rice/mask.zarr", "mask")
    ds = Store(repo / "data/datasets/rice.zarr", "dataset")
    cam = "robot0_eye_in_hand_image"
    z = ds.array(schema.spatial_semantic_key(cam))[:]
    assert z.shape == (16, 2, 128, 128) and z.dtype == np.float16
    np.testing.assert_array_equal(z[:, 0], mask.array(schema.mask_key(cam))[:] / np.float32(255))
    np.testing.assert_array_equal(z[:, 1], depth.array(schema.depth_key(cam))[:])
    np.testing.assert_array_equal(ds.array("action")[:], imported.array("action")[:])
    np.testing.assert_array_equal(ds.episode_ends, imported.episode_ends)
    assert ds.episode_names == ["demo_1", "demo_2"]
    assert ds.attrs["source"]["sha256"] == imported.attrs["source"]["sha256"]
    assert ds.attrs["prompt"] == "rice. bowl." and ds.attrs["smoke_models"] is True
    assert set(ds.attrs["models"]) == {"detector", "segmenter", "depth"}
    assert all(len(m["weights_sha256"]) == 64 for m in ds.attrs["models"].values())
    assert ds.attrs["inputs"]["mask"]["models"]["detector"] == mask.attrs["models"]["detector"]
    total = ds.stats("action")
    np.testing.assert_allclose(
        total["sum"].sum(axis=0), imported.array("action")[:].sum(axis=0), rtol=1e-5, atol=1e-6
    )
    lock = (repo / "dvc.lock").read_text()
    start = time.perf_counter()
    again = dvc(repo, "repro", env=ray_env)
    assert ran(again) == set() and "up to date" in again.stdout
    assert time.perf_counter() - start < 60  # generous: a no-op repro; the benchmark times it
    assert (repo / "dvc.lock").read_text() == lock


def test_in_process_stages_give_the_same_bytes(repo: Path) -> None:
    """`ray.enabled: false` (no stage lists ray.*): the models run in the stage's process. The
    invalidation tests below use it; forced re-runs must match the Ray-built stores exactly."""
    before = lock_md5(repo)
    edit_params(repo, {"ray.enabled": False})
    assert ran(dvc(repo, "repro")) == {"check"}  # every edit of params.yaml is checked
    res = dvc(repo, "repro", "-f", "--single-item", "depth@rice", "segment@cereal")
    assert ran(res) == {"depth@rice", "segment@cereal"}
    assert lock_md5(repo) == before


def test_reprompt_reruns_its_variant_only(repo: Path, ray_env: dict[str, str]) -> None:
    before = lock_md5(repo)
    depth_json = repo / "data/features/cereal/depth.zarr/zarr.json"
    stamp = depth_json.stat().st_mtime_ns
    edit_params(repo, {"variants.cereal.prompt": "cereal. spoon."})
    res = dvc(repo, "repro", env=ray_env)
    assert ran(res) == {"check", "segment@cereal", "assemble@cereal"}
    after = lock_md5(repo)
    assert after["data/features/cereal/mask.zarr"] != before["data/features/cereal/mask.zarr"]
    assert {
        k: v for k, v in after.items() if "cereal/mask" not in k and "cereal.zarr" not in k
    } == {k: v for k, v in before.items() if "cereal/mask" not in k and "cereal.zarr" not in k}
    assert depth_json.stat().st_mtime_ns == stamp  # no depth frame recomputed
    assert Store(repo / "data/datasets/cereal.zarr").attrs["prompt"] == "cereal. spoon."
    # Back to the earlier prompt: DVC's run-cache restores both outputs without a model run.
    edit_params(repo, {"variants.cereal.prompt": "cereal. bowl."})
    back = dvc(repo, "repro", env=ray_env)
    assert ran(back) == {"check"}
    assert "Stage 'segment@cereal' is cached - skipping run" in back.stdout
    assert lock_md5(repo) == before


def test_depth_settings_rerun_depth_and_assemble(repo: Path, ray_env: dict[str, str]) -> None:
    edit_params(repo, {"depth.low": 0.1})
    res = dvc(repo, "repro", env=ray_env)
    assert ran(res) == {
        "check",
        "depth@rice",
        "depth@cereal",
        "assemble@rice",
        "assemble@cereal",
    }


def test_segment_settings_rerun_segment_and_assemble(repo: Path, ray_env: dict[str, str]):
    edit_params(repo, {"segment.max_detections": 4})
    res = dvc(repo, "repro", env=ray_env)
    assert ran(res) == {
        "check",
        *(f"{s}@{v}" for s in ("segment", "assemble") for v in ("rice", "cereal")),
    }
    mask = Store(repo / "data/features/rice/mask.zarr")
    assert mask.array(schema.detection_keys("robot0_eye_in_hand_image")["boxes"]).shape[1] == 4


def test_variant_add_runs_only_its_stages(repo: Path, ray_env: dict[str, str]) -> None:
    s2 = Path(sys.executable).parent / "s2"
    res = subprocess.run(
        [str(s2), "variant", "add", "bowl", "--from", "rice", "--prompt", "bowl."],
        cwd=repo,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "variants.bowl" in res.stdout
    text = (repo / "params.yaml").read_text()
    assert "# a variant = a source seen through a prompt" in text  # comments survive
    # In the style of its neighbours (edit_params, ruamel's round trip, dropped their quotes).
    assert "  bowl: {source: rice, prompt: bowl.}\n" in text
    listed = subprocess.run(
        [str(s2), "variant", "list"], cwd=repo, capture_output=True, text=True, check=True
    ).stdout
    assert re.search(r"bowl\s+rice\s+'bowl.'\s+\[changed: segment@bowl", listed)
    assert re.search(r"rice\s+rice\s+'rice. bowl.'\s+\[up to date\]", listed)
    out = dvc(repo, "repro", env=ray_env)
    assert ran(out) == {"check", "segment@bowl", "assemble@bowl"}


def test_model_folders_are_dependencies(repo: Path, tmp_path: Path) -> None:
    saved = tmp_path / "saved"
    shutil.copytree(repo / "weights", saved)
    try:
        write_tiny_models(tmp_path / "other", seed=7)
        shutil.rmtree(repo / "weights/depth")
        shutil.copytree(tmp_path / "other/depth", repo / "weights/depth")
        status = dvc(repo, "status").stdout
        changed = set(re.findall(r"^(\S+@\S+):", status, re.M))
        assert changed == {"depth@rice", "depth@cereal"}
        shutil.rmtree(repo / "weights/detector")
        shutil.copytree(tmp_path / "other/detector", repo / "weights/detector")
        status = dvc(repo, "status").stdout
        changed = set(re.findall(r"^(\S+@\S+):", status, re.M))
        assert changed == {
            "depth@rice",
            "depth@cereal",
            "segment@rice",
            "segment@cereal",
            "segment@bowl",
        }
    finally:
        shutil.rmtree(repo / "weights")
        shutil.copytree(saved, repo / "weights")
    assert "up to date" in dvc(repo, "status").stdout


def test_new_source_runs_import_and_depth(repo: Path, ray_env: dict[str, str]) -> None:
    write_sample_bags(repo / "data/raw/bags", instance="rice", episodes=2, seed=3)
    edit_params(
        repo,
        {
            "sources.bags": {
                "kind": "bags",
                "path": "data/raw/bags",
                "fps": 10,
                "image_topic": "/camera/color/image_raw",
                "image_key": "robot0_eye_in_hand_image",
                "state_topic": "/franka/joint_states",
                "action_topic": "/servo/ee_velocity_cmd",
            }
        },
    )
    res = dvc(repo, "repro", env=ray_env)
    assert ran(res) == {"check", "import@bags", "depth@bags"}
    depth = Store(repo / "data/features/bags/depth.zarr", "depth")
    assert depth.array("robot0_eye_in_hand_depth").shape[0] == depth.n_frames > 0


def test_killed_worker_is_retried_with_equal_result(
    repo: Path, ray_env: dict[str, str], tmp_path: Path
) -> None:
    edit_params(repo, {"ray.enabled": True})
    before = lock_md5(repo)
    fault = {"S2_FAULT_KILL_ITEM": "1", "S2_FAULT_DIR": str(tmp_path)}
    res = dvc(repo, "repro", "-f", "--single-item", "segment@rice", env={**ray_env, **fault})
    assert ran(res) == {"segment@rice"}
    assert (tmp_path / "killed-1").exists()  # the worker did die, and the item was redone
    assert lock_md5(repo) == before


def test_stage_killed_outright_leaves_nothing_complete(repo: Path, ray_env: dict[str, str]) -> None:
    before = lock_md5(repo)
    out = repo / "data/features/cereal/mask.zarr"
    env = dict(os.environ, **ray_env)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env['PATH']}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dvc", "repro", "-f", "--single-item", "segment@cereal"],
        cwd=repo,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.parent.glob(".mask.zarr.partial-*")):
        time.sleep(0.05)
    assert list(out.parent.glob(".mask.zarr.partial-*")), "the stage never started writing"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "zarr.json").exists()  # nothing that looks complete
    assert Store(repo / "data/datasets/cereal.zarr").n_frames == 16  # downstream untouched
    # DVC restores the killed stage's output from its cache (the same inputs ran before); a
    # forced re-run computes it again: both give the bytes of the undisturbed run.
    dvc(repo, "repro", env=ray_env)
    assert lock_md5(repo) == before
    res = dvc(repo, "repro", "-f", "--single-item", "segment@cereal", env=ray_env)
    assert ran(res) == {"segment@cereal"}
    assert lock_md5(repo) == before


def test_two_node_cluster_gives_the_same_stores(repo: Path) -> None:
    before = lock_md5(repo)
    cluster = RayCluster(head_cpus=1)
    try:
        cluster.add_node(cpus=1)
        assert cluster.nodes() == 2
        # The default pool: one actor per CPU, here one per node, each on the one torch thread
        # of the run before (a frame's bits depend on the thread count, not on the actors);
        # ray.* re-runs nothing by itself.
        edit_params(repo, {"ray.actors": None})
        assert ran(dvc(repo, "repro", env={"RAY_ADDRESS": cluster.address})) == {"check"}
        res = dvc(
            repo,
            "repro",
            "-f",
            "--single-item",
            "depth@rice",
            "segment@rice",
            env={"RAY_ADDRESS": cluster.address},
        )
        assert ran(res) == {"depth@rice", "segment@rice"}
    finally:
        cluster.stop()
    assert lock_md5(repo) == before


@pytest.fixture
def s3(tmp_path: Path) -> Iterator[dict[str, str]]:
    """moto's S3 server on 127.0.0.1 with a bucket; stopped by its pid."""
    import boto3

    port = free_port()
    server = Path(sys.executable).parent / "moto_server"
    proc = subprocess.Popen(
        [str(server), "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    env = {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
    }
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 30
        while True:
            try:
                boto3.client(
                    "s3",
                    endpoint_url=url,
                    aws_access_key_id="testing",
                    aws_secret_access_key="testing",
                    region_name="us-east-1",
                ).create_bucket(Bucket="team-features")
                break
            except Exception:
                if time.time() > deadline:
                    raise
                time.sleep(0.2)
        yield {"url": url, **env}
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_teammates_pull_features_instead_of_recomputing(
    repo: Path, tmp_path: Path, s3: dict[str, str]
) -> None:
    """dvc push, a fresh clone, dvc pull: status clean and repro runs nothing (local and S3)."""
    env = {k: v for k, v in s3.items() if k != "url"}
    dvc(
        repo,
        "add",
        "-q",
        "data/raw/rice.hdf5",
        "data/raw/cereal.hdf5",
        "data/raw/bags",
        "weights/detector",
        "weights/segmenter",
        "weights/depth",
    )
    dvc(repo, "remote", "add", "-d", "team", str(tmp_path / "remote"))
    dvc(repo, "remote", "add", "s3", "s3://team-features/s2")
    dvc(repo, "remote", "modify", "s3", "endpointurl", s3["url"])
    subprocess.run(["git", "add", "-A"], cwd=repo, check=True)
    subprocess.run(["git", "commit", "-qm", "pipeline"], cwd=repo, check=True)
    for remote in ("team", "s3"):
        dvc(repo, "push", "-r", remote, env=env)
        clone = tmp_path / f"clone-{remote}"
        subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True)
        assert not (clone / "data/datasets/rice.zarr").exists()
        dvc(clone, "pull", "-r", remote, env=env)
        assert "Data and pipelines are up to date" in dvc(clone, "status").stdout
        assert ran(dvc(clone, "repro", env=env)) == set()
        pulled = Store(clone / "data/datasets/rice.zarr", "dataset")
        mine = Store(repo / "data/datasets/rice.zarr", "dataset")
        key = schema.spatial_semantic_key("robot0_eye_in_hand_image")
        np.testing.assert_array_equal(pulled.array(key)[:], mine.array(key)[:])
