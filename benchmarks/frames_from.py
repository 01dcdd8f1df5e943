"""Benchmark: how a Ray actor gets its frames, `ray.frames_from: store` against `driver`.

    .venv/bin/python benchmarks/frames_from.py [--episodes 4] [--frames 32] [--size 256]
        [--actors 2] [--repeat 2] [--workdir DIR]

Nodes that cannot see the driver's disk need their frames from somewhere else: the driver can
read each work item's frames and ship them through Ray's object store (`driver`), or the
workers can read the store from an object-store URL (zarr v3 over S3). Side by side, on one
machine, with the tiny models (so that moving the frames is as large a part of the cost as it
can be) and the HDF5 sample's wrist camera at --size px:

1. depth@ and segment@ through `build_depth` / `build_masks` on one local Ray instance (started
   once, outside the timings), `store` and `driver` alternating, best of --repeat: frames/s
   from the executor's call (the actors' start and model load included, alike for both) to the
   last result. (Ray Data hands results over in bursts, so a first-to-last "steady state"
   would flatter `store`.) The stores of both are compared
   file by file with a run in this process (`ray.enabled: false`).
2. Reading alone, the frames of every work item in order: from the local store (what each
   actor does under `store`); read here, `ray.put` and fetched by an actor (`driver`'s path,
   without the model); and through zarr from an S3 bucket (moto's server on 127.0.0.1, the
   store uploaded whole), as a worker reading an object-store URL would.
"""

from __future__ import annotations

# ruff: noqa: E402  (the imports follow the sys.path fix below)
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent  # this folder would hide nothing, but Ray's workers
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]  # inherit sys.path

import argparse
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from pipeline.config import Hdf5SourceConfig, depth_stage, parse_params, segment_stage
from pipeline.execution import Executor, Result, Task, WorkItem, plan_items
from pipeline.execution.ray_executor import RayExecutor
from pipeline.features.models.tiny import write_tiny_models
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.depth import build_depth
from pipeline.stages.segment import build_masks
from pipeline.store import Store

CAM = "robot0_eye_in_hand_image"


class Timed:
    """Passes a map through, noting when each result reaches the driver."""

    def __init__(self, inner: Executor) -> None:
        self.inner = inner
        self.times: list[float] = []
        self.items: list[WorkItem] = []

    def map(self, task: Task, items: Sequence[WorkItem]) -> Iterator[Result]:
        self.items, self.times = list(items), [time.perf_counter()]
        for result in self.inner.map(task, items):
            self.times.append(time.perf_counter())
            yield result

    def rate(self) -> float:
        """Frames/s from the map's call (actors started, models loaded) to its last result."""
        return sum(i.frames for i in self.items) / max(1e-9, self.times[-1] - self.times[0])


def digest(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(path.rglob("*")):
        if f.is_file():
            h.update(str(f.relative_to(path)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def params(tiny: Path, ray: dict[str, Any]) -> Any:
    return parse_params(
        {
            "models": {"dir": str(tiny)},
            "sources": {"s": {"kind": "hdf5", "path": "x.hdf5"}},
            "variants": {"s": {"source": "s", "prompt": "rice. bowl."}},
            "ray": {"threads_per_actor": 1, "frames_per_task": 16, **ray},
            "cache": {"enabled": False},
        }
    )


def stages(args: argparse.Namespace, work: Path, imported: Path, tiny: Path) -> None:
    local = params(tiny, {"enabled": False})
    build_depth(depth_stage(local), imported, work / "depth-local.zarr", force=True)
    build_masks(segment_stage(local, "s"), imported, work / "mask-local.zarr", force=True)
    best: dict[tuple[str, str], float] = {}
    same = True
    ray_cfg = params(tiny, {"actors": args.actors}).ray
    with RayExecutor(ray_cfg):
        for _ in range(args.repeat):
            for mode in ("store", "driver"):
                p = params(tiny, {"actors": args.actors, "frames_from": mode})
                for kind, build, cfg in (
                    ("depth", build_depth, depth_stage(p)),
                    ("mask", build_masks, segment_stage(p, "s")),
                ):
                    timed = Timed(RayExecutor(p.ray))
                    out = work / f"{kind}-{mode}.zarr"
                    build(cfg, imported, out, executor=timed, force=True)  # type: ignore[arg-type]
                    fps = timed.rate()
                    best[kind, mode] = max(best.get((kind, mode), 0.0), fps)
                    same &= digest(out) == digest(work / f"{kind}-local.zarr")
    for kind in ("depth", "mask"):
        s, d = best[kind, "store"], best[kind, "driver"]
        print(
            f"{kind}@ frames/s, actors' start to the last result: store {s:.1f}, "
            f"driver {d:.1f} (driver/store {d / s:.2f})"
        )
    print(f"stores equal to the in-process run's, file by file: {same}")


def reads(args: argparse.Namespace, work: Path, imported: Path) -> None:
    import ray
    import zarr

    store = Store(imported, "imported")
    items = plan_items(store, 16, 8)
    frames = store.n_frames

    def local() -> float:
        start = time.perf_counter()
        for item in items:
            store.read_rows(CAM, slice(item.start, item.stop))
        return frames / (time.perf_counter() - start)

    @ray.remote(num_cpus=0)
    class Sink:
        def take(self, rows: np.ndarray) -> int:
            return int(rows.shape[0])

    def shipped() -> float:
        sink = Sink.remote()  # type: ignore[attr-defined]
        ray.get(sink.take.remote(np.zeros((1, 1, 1, 3), np.uint8)))
        start = time.perf_counter()
        for item in items:
            rows = store.read_rows(CAM, slice(item.start, item.stop))
            ray.get(sink.take.remote(ray.put(rows)))
        return frames / (time.perf_counter() - start)

    server = shutil.which("moto_server", path=str(Path(sys.executable).parent))
    assert server, "moto_server is installed with the dev extras"
    port = 39000 + os.getpid() % 2000
    proc = subprocess.Popen(
        [server, "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        import boto3

        url = f"http://127.0.0.1:{port}"
        keys = {"aws_access_key_id": "testing", "aws_secret_access_key": "testing"}
        s3 = boto3.client("s3", endpoint_url=url, region_name="us-east-1", **keys)
        for _ in range(150):
            try:
                s3.create_bucket(Bucket="frames")
                break
            except Exception:
                time.sleep(0.2)
        for f in imported.rglob("*"):
            if f.is_file():
                s3.upload_file(str(f), "frames", f"s.zarr/{f.relative_to(imported)}")
        options = {"endpoint_url": url, "key": "testing", "secret": "testing"}

        def over_s3() -> float:
            group = zarr.open_group("s3://frames/s.zarr", mode="r", storage_options=options)
            arr = group[f"data/{CAM}"]
            assert isinstance(arr, zarr.Array)
            start = time.perf_counter()
            for item in items:
                rows = np.asarray(arr[item.start : item.stop])
            assert rows.shape[1:] == store.array(CAM).shape[1:]
            return frames / (time.perf_counter() - start)

        with RayExecutor(params(Path("."), {}).ray):
            best = {"local": 0.0, "shipped": 0.0, "s3": 0.0}
            for _ in range(args.repeat):
                best["local"] = max(best["local"], local())
                best["shipped"] = max(best["shipped"], shipped())
                best["s3"] = max(best["s3"], over_s3())
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    print(
        "reading the frames alone, frames/s: local store {local:.0f}; read here + ray.put + "
        "an actor's get {shipped:.0f}; zarr over S3 (moto on 127.0.0.1) {s3:.0f}".format(**best)
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="s2-frames-from-"))
    work.mkdir(parents=True, exist_ok=True)
    imported, tiny = work / "s.zarr", work / "tiny"
    if not imported.exists():
        h5 = work / "s.hdf5"
        write_sample_hdf5(
            h5,
            instance="rice",
            demos=args.episodes,
            seed=3,
            frames=args.frames,
            cameras=[CAM.removesuffix("_image")],
            size=args.size,
        )
        import_hdf5(Hdf5SourceConfig("hdf5", str(h5), cameras=[CAM]), imported)
    if not tiny.exists():
        write_tiny_models(tiny)
    load = os.getloadavg()[0]
    print(
        f"{os.cpu_count()} CPUs, load {load:.1f}; {args.episodes} episodes x {args.frames} "
        f"frames of {args.size} px, {args.actors} actors, tiny models"
    )
    stages(args, work, imported, tiny)
    reads(args, work, imported)


if __name__ == "__main__":
    main()
