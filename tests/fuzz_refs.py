"""References for the hostile-input tests: what an import of a damaged input must equal.

Run in the fuzz workers (they read damaged files, which could crash a C library):

- `hdf5_expected`: the file read with plain h5py, the documented way (demos in numeric order;
  cameras are uint8 (T,H,W,3); floats as float32, integers as they are) and compared with
  the store read with plain zarr. Independent of the importer's code.
- `rewrite_bag`: the messages rosbags can read from a damaged bag, written again as a clean
  bag of the same format; importing that clean bag is the reference for the damaged one (an
  import that succeeds must be a function of what can be read, and refuse to import less
  than the bag declares).
- `store_consistent`: every array read through `pipeline.store.Store` equals zarr's own read.
- `ray_plan`: the actor plan `check_cluster` makes for a `ray` section on the cluster that
  RAY_ADDRESS names, or its refusal; `ray_hold` / `ray_autoscaler`: the cluster made busy, or
  given the node groups an autoscaler publishes, for the variants after it.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
from pathlib import Path
from typing import Any

import numpy as np

DEMO = re.compile(r"demo_(\d+)")


def hdf5_expected(src: str, store: str) -> dict[str, Any]:
    import h5py
    import zarr

    with h5py.File(src, "r") as f:
        data = f["data"]
        demos = sorted((int(m[1]), n) for n in data if (m := DEMO.fullmatch(n)))
        names = [n for _, n in demos]
        obs0 = data[names[0]]["obs"]
        # Groups under obs/ (Isaac Lab Mimic's datagen_info) are not imported by default.
        keys = sorted(k for k in obs0 if isinstance(obs0.get(k), h5py.Dataset))
        expected: dict[str, np.ndarray] = {}
        for key in keys:
            parts = [np.asarray(data[n]["obs"][key][()]) for n in names]
            dtype = parts[0].dtype
            stored = np.float32 if dtype.kind == "f" else dtype.newbyteorder("=")
            if dtype == np.uint8 and parts[0].ndim == 4 and parts[0].shape[-1] == 3:
                stored = np.uint8
            expected[key] = np.concatenate(parts).astype(stored)
        expected["action"] = np.concatenate(
            [np.asarray(data[n]["actions"][()]) for n in names]
        ).astype(np.float32)
        lengths = [len(data[n]["actions"]) for n in names]
    group = zarr.open_group(store, mode="r")
    got = sorted(group["data"].array_keys())
    if got != sorted(expected):
        return {"equal": False, "why": f"arrays {got}, expected {sorted(expected)}"}
    for key, want in expected.items():
        have = np.asarray(group[f"data/{key}"][:])
        if have.dtype != want.dtype or not np.array_equal(have, want):
            return {"equal": False, "why": f"data/{key} differs ({have.dtype} vs {want.dtype})"}
        if have.dtype.kind == "f" and not np.isfinite(have).all():
            return {"equal": False, "why": f"data/{key} holds NaN or inf (default policy: fail)"}
    ends = np.asarray(group["meta/episode_ends"][:])
    if not np.array_equal(ends, np.cumsum(lengths)):
        return {"equal": False, "why": f"episode_ends {ends.tolist()}, expected lengths {lengths}"}
    if [str(s) for s in group["meta/episode_name"][:]] != names:
        return {"equal": False, "why": "episode names differ"}
    return {"equal": True, "why": ""}


def store_consistent(path: str) -> dict[str, Any]:
    import zarr

    from pipeline.store import Store

    store = Store(path)
    raw = zarr.open_group(path, mode="r")
    for name, arr in store.iter_arrays():
        mine = store.read(name) if arr.ndim == 0 else store.read_rows(name, slice(0, arr.shape[0]))
        theirs = np.asarray(raw[name][...])
        if mine.shape != theirs.shape or not np.array_equal(mine, theirs, equal_nan=True):
            return {"equal": False, "why": f"{name} reads differently"}
    return {"equal": True, "why": "", "frames": store.n_frames}


def on_small_disk(disk: str, size: str, inodes: int, argv: list[str]) -> dict[str, Any]:
    """`s2 ARGV` with `disk` a tmpfs of `size` bytes and `inodes` inodes (a worker started in
    a private mount namespace: `unshare -rm`); the run as a `cli` job's, and what it left on
    the disk."""
    import subprocess

    from tests.fuzz_worker import run_cli

    opts = f"size={size},nr_inodes={inodes}"
    subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", disk], check=True)
    try:
        result = run_cli(argv)
        result["left"] = sorted(p.name for p in Path(disk).iterdir())
    finally:
        subprocess.run(["umount", "-l", disk], check=False)
    return result


def rewrite_bag(src: str, fmt: str, dst: str) -> dict[str, Any]:
    """Write every message rosbags can read from `src` into a clean bag at `dst`."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    from pipeline.sources.bags.files import Stager, find_bags

    ros1 = fmt == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    bag = find_bags([Path(src)])[0]
    stager = Stager(Path(dst).parent / "stage")
    stager.root.mkdir(exist_ok=True)
    messages: list[tuple[str, str, int, bytes]] = []
    with AnyReader(stager.paths(bag)) as reader:
        for conn, t, raw in reader.messages():
            messages.append((conn.topic, conn.msgtype, t, bytes(raw)))
    writer: Any
    if ros1:
        writer = Writer1(Path(dst))
    else:
        plugin = StoragePlugin.SQLITE3 if fmt == "sqlite3" else StoragePlugin.MCAP
        writer = Writer2(Path(dst), version=9, storage_plugin=plugin)
    conns: dict[tuple[str, str], Any] = {}
    with writer:
        for topic, msgtype, t, raw in messages:
            if msgtype not in store.fielddefs:
                continue
            if (topic, msgtype) not in conns:
                conns[topic, msgtype] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic, msgtype], t, raw)
    digest = hashlib.sha256()
    for topic, msgtype, t, raw in messages:
        digest.update(f"{topic}\0{msgtype}\0{t}\0{len(raw)}\0".encode() + raw)
    return {"messages": len(messages), "sha256": digest.hexdigest()}


def _ray_session() -> Any:
    """This worker's Ray session on RAY_ADDRESS, started once and kept for the next job."""
    import logging

    import ray

    if not ray.is_initialized():
        ray.init(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    return ray


def ray_plan(section: dict[str, Any]) -> dict[str, Any]:
    """`check_cluster` for the `ray` section given (validated as params.yaml's): the plan, or
    the one-line message of the S2Error it raised."""
    from pipeline.config import parse_params
    from pipeline.errors import S2Error
    from pipeline.execution.ray_executor import check_cluster

    _ray_session()
    try:
        plan = check_cluster(parse_params({"ray": section}).ray)
    except S2Error as exc:
        return {"refused": str(exc)}
    return {"actors": plan.actors, "waits": plan.waits, "note": plan.note}


def ray_hold(cpus: float) -> dict[str, Any]:
    """Hold `cpus` CPUs of the cluster with an idle detached actor (0: release them), so that
    any worker may release what another one holds."""
    ray = _ray_session()
    name, namespace = "s2-test-holder", "s2-tests"
    with contextlib.suppress(ValueError):  # ValueError: none held
        ray.kill(ray.get_actor(name, namespace=namespace))
    if cpus:

        @ray.remote(num_cpus=cpus)
        class Holder:
            def ready(self) -> bool:
                return True

        options = {"name": name, "namespace": namespace, "lifetime": "detached"}
        holder = Holder.options(**options).remote()  # type: ignore[attr-defined]
        ray.get(holder.ready.remote(), timeout=60)
    return {"free": dict(ray.available_resources())}


def ray_autoscaler(groups: list[dict[str, Any]] | None) -> dict[str, Any]:
    """Publish `groups` ({name, resources, min_count, max_count}) as the cluster's node groups,
    where an autoscaler (v2, KubeRay's) publishes them in the GCS; None removes them."""
    import ray._raylet as raylet
    from ray.core.generated import autoscaler_pb2
    from ray.experimental.internal_kv import _internal_kv_del, _internal_kv_put

    _ray_session()
    key, namespace = raylet.GCS_AUTOSCALER_CLUSTER_CONFIG_KEY, raylet.GCS_AUTOSCALER_STATE_NAMESPACE
    if groups is None:
        _internal_kv_del(key, namespace=namespace)
        return {"published": False}
    config = autoscaler_pb2.ClusterConfig()
    for g in groups:
        group = config.node_group_configs.add()
        group.name, group.min_count, group.max_count = g["name"], g["min_count"], g["max_count"]
        for name, value in g["resources"].items():
            group.resources[name] = int(value)
    _internal_kv_put(key, config.SerializeToString(), overwrite=True, namespace=namespace)
    return {"published": True}


def export_matches(dataset: str, out: str, fmt: str) -> dict[str, Any]:
    """An export of `dataset` (read with plain zarr, its RGB from the imported store it names)
    against the export read with zarr (format 2) or h5py: every array equal."""
    import h5py
    import zarr

    ds = zarr.open_group(dataset, mode="r")
    cams = list(ds.attrs["cameras"])
    ends = ds["meta/episode_ends"][:]
    vectors = [k for k, a in ds["data"].arrays() if a.ndim <= 2]
    want: dict[str, np.ndarray] = {k: ds[f"data/{k}"][:] for k in vectors}
    rgb = Path(dataset).parent / Path(ds.attrs["inputs"]["imported"]["path"]).name
    for cam in cams:
        base = cam.removesuffix("_image")
        want[f"{base}_spatial_semantic"] = ds[f"data/{base}_spatial_semantic"][:]
        if (rgb / "zarr.json").is_file():
            want[cam] = zarr.open_group(rgb, mode="r")[f"data/{cam}"][:]
    got: dict[str, np.ndarray] = {}
    if fmt == "diffusion-policy":
        root = zarr.open_group(out, mode="r", zarr_format=2)
        got = {k: a[:] for k, a in root["data"].arrays()}
        for cam in cams:
            key = f"{cam.removesuffix('_image')}_spatial_semantic"
            got[key] = np.moveaxis(got[key], -1, 1)
        if not np.array_equal(root["meta/episode_ends"][:], ends):
            return {"equal": False, "why": "episode_ends differ"}
    else:
        with h5py.File(out, "r") as f:
            demos = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
            parts: dict[str, list[np.ndarray]] = {}
            for name in demos:
                demo = f["data"][name]
                for key in demo["obs"]:
                    parts.setdefault(key, []).append(demo["obs"][key][()])
                parts.setdefault("action", []).append(demo["actions"][()])
        got = {k: np.concatenate(v) for k, v in parts.items()}
        for cam in cams:
            base = cam.removesuffix("_image")
            mask, depth = got.pop(f"{base}_mask"), got.pop(f"{base}_depth")
            got[f"{base}_spatial_semantic"] = np.concatenate([mask, depth], -1).transpose(
                0, 3, 1, 2
            )
    if sorted(got) != sorted(want):
        return {"equal": False, "why": f"keys {sorted(got)} != {sorted(want)}"}
    for key, value in want.items():
        if value.dtype != got[key].dtype or not np.array_equal(value, got[key], equal_nan=True):
            return {"equal": False, "why": f"{key} differs"}
    return {"equal": True, "why": ""}
