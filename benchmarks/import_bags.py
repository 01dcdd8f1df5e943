"""Bag import against a bare rosbags read of the same topics, and its memory against bag length.

Writes a teleoperation-like bag (30 Hz 640x480 rgb8 camera, 100 Hz joint states, 50 Hz
TwistStamped commands) with rosbags' mcap writer, then times, in one process and on a warm page
cache: (a) AnyReader reading and deserializing every message of the three topics, (b)
`import_bags` at 10 and at 30 fps. Peak RSS is measured in fresh processes importing a short and
a long bag. Ratios are printed last. Goals: import / read <= 1.5; RSS independent of length.
Frames are camera-like (pipeline.samples.camera: textured, sigma-2 sensor noise). The import
also writes the store (the default storage: lossless JPEG-XL, one chunk per 640x480 frame)
and hashes every byte of the bag (sha256, in a child process), so on two cores its floor is
about (read + encode + hash) / 2. 'cold' is a first import; 'warm' a re-import of the same bag
(other params), whose file digests come from the digest cache.

    .venv/bin/python benchmarks/import_bags.py [--seconds 60] [--short 20] [--repeat 2]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from pipeline import schema
from pipeline.config import BagSourceConfig
from pipeline.samples.camera import camera_frames
from pipeline.sources.bags import import_bags
from pipeline.store import StoreWriter

NS = 1_000_000_000
TOPICS = {
    "/camera/color/image_raw": ("sensor_msgs/msg/Image", 30.0),
    "/franka/joint_states": ("sensor_msgs/msg/JointState", 100.0),
    "/servo/ee_velocity_cmd": ("geometry_msgs/msg/TwistStamped", 50.0),
}


def write_bag(path: Path, seconds: float) -> None:
    """One bag of `seconds` s; header stamps a few ms behind log time, as recorded."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    t = ts.types
    frames = camera_frames(8)

    def header(stamp: int) -> Any:
        time_ = t["builtin_interfaces/msg/Time"](sec=stamp // NS, nanosec=stamp % NS)
        return t["std_msgs/msg/Header"](stamp=time_, frame_id="f")

    def build(msgtype: str, stamp: int, k: int) -> Any:
        if msgtype == "sensor_msgs/msg/Image":
            return t[msgtype](
                header=header(stamp), height=480, width=640, encoding="rgb8", is_bigendian=0,
                step=1920, data=frames[k % len(frames)].ravel(),
            )  # fmt: skip
        if msgtype == "sensor_msgs/msg/JointState":
            q = np.sin(np.arange(7) + k / 100)
            names = [f"panda_joint{i}" for i in range(1, 8)]
            return t[msgtype](
                header=header(stamp), name=names, position=q, velocity=q, effort=np.zeros(0)
            )
        v3 = t["geometry_msgs/msg/Vector3"]
        twist = t["geometry_msgs/msg/Twist"](linear=v3(k, 0.0, 0.0), angular=v3(0.0, 0.0, 0.0))
        return t[msgtype](header=header(stamp), twist=twist)

    start = 1_700_000_000 * NS
    events = sorted(
        (start + round(k * NS / hz) + 3_000_000, topic, k)
        for topic, (_, hz) in TOPICS.items()
        for k in range(int(seconds * hz))
    )
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {
            topic: w.add_connection(topic, msgtype, typestore=ts)
            for topic, (msgtype, _) in TOPICS.items()
        }
        for log, topic, k in events:
            msgtype = TOPICS[topic][0]
            msg = build(msgtype, log - 3_000_000, k)
            w.write(conns[topic], log, bytes(ts.serialize_cdr(msg, msgtype)))


def bare_read(bag: Path) -> int:
    """What any importer must at least do: read and deserialize every message of the topics."""
    n = 0
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in TOPICS]
        for conn, _, raw in reader.messages(connections=conns):
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return n


def sha256_files(files: list[Path]) -> str:
    digest = hashlib.sha256()
    for f in files:
        with f.open("rb") as fh:
            while chunk := fh.read(1 << 20):
                digest.update(chunk)
    return digest.hexdigest()


def store_alone(out: Path, n: int) -> None:
    """The store's own cost for n frames: copy, blosc encode, write (no bag involved)."""
    frames = camera_frames(8)
    with StoreWriter(out, "imported", force=True) as w:
        w.add_array("image", (480, 640, 3), np.uint8)
        w.add_array("action", (6,), np.float32)
        for i in range(n):
            w.append("image", frames[i % 8][None])
            w.append("action", np.zeros((1, 6), np.float32))
        w.end_episode()
        w.commit(schema.provenance(params={}, source={}))


def config(fps: float) -> BagSourceConfig:
    return BagSourceConfig(
        kind="bags",
        path="",
        fps=fps,
        image_topic="/camera/color/image_raw",
        state_topic="/franka/joint_states",
        action_topic="/servo/ee_velocity_cmd",
    )


def timed(fn: Any, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def child(bag: Path, out: Path) -> None:
    """Import in a fresh process and print its peak RSS in MB."""
    import_bags(config(30.0), out, inputs=[bag], force=True)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def peak_rss(bag: Path, out: Path) -> float:
    cmd = [sys.executable, __file__, "--child", str(bag), str(out)]
    return float(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.split()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--short", type=float, default=20.0, help="length of the short bag for RSS")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--child", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(*args.child)
        return
    with tempfile.TemporaryDirectory(prefix="s2-bench-") as tmp:
        os.environ["S2_CACHE_DIR"] = tmp  # never touch the user's digest cache
        long_bag, short_bag = Path(tmp, "long"), Path(tmp, "short")
        t = time.perf_counter()
        write_bag(long_bag, args.seconds)
        size = sum(f.stat().st_size for f in long_bag.iterdir()) / 2**20
        print(f"wrote a {args.seconds:g} s bag, {size:.0f} MB, in {time.perf_counter() - t:.1f} s")
        n = bare_read(long_bag)  # warm the page cache
        read = timed(lambda: bare_read(long_bag), args.repeat)
        print(f"bare rosbags read + deserialize of {n} messages: {read:.2f} s")
        sha = timed(lambda: sha256_files(sorted(long_bag.iterdir())), 1)
        print(f"for scale: sha256 of the bag's bytes alone (the provenance hash): {sha:.2f} s")
        frames = int(args.seconds * 30)
        store = timed(lambda: store_alone(Path(tmp, "alone.zarr"), frames), 1)
        print(f"for scale: StoreWriter alone writing {frames} 640x480 frames: {store:.2f} s")
        imports: dict[tuple[float, str], float] = {}
        for fps in (10.0, 30.0):
            out = Path(tmp, f"out{fps:g}.zarr")
            for cache in ("cold", "warm"):

                def run(fps: float = fps, out: Path = out, cache: str = cache) -> None:
                    if cache == "cold":  # a fresh digest cache: every byte is hashed
                        os.environ["S2_CACHE_DIR"] = tempfile.mkdtemp(dir=tmp)
                    import_bags(config(fps), out, inputs=[long_bag], force=True)

                imports[fps, cache] = timed(run, args.repeat)
                print(
                    f"import_bags at {fps:g} fps, {cache} digest cache: {imports[fps, cache]:.2f} s"
                )
        write_bag(short_bag, args.short)
        rss_short = peak_rss(short_bag, Path(tmp, "s.zarr"))
        rss_long = peak_rss(long_bag, Path(tmp, "l.zarr"))
        print(f"peak RSS importing at 30 fps: {args.short:g} s bag {rss_short:.0f} MB, "
              f"{args.seconds:g} s bag {rss_long:.0f} MB")  # fmt: skip
        for (fps, cache), wall in imports.items():
            print(f"ratio import/read at {fps:g} fps, {cache}: {wall / read:.2f} (goal <= 1.5)")
        print(
            f"ratio peak RSS {args.seconds:g} s / {args.short:g} s bag: "
            f"{rss_long / rss_short:.2f} (goal ~1.0)"
        )


if __name__ == "__main__":
    main()
