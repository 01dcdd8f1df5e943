"""Writing bags for the bag tests with rosbags' own writers, and what they should import as.

Synthetic episodes encode what was written in the values (an image's red channel is its index,
joint positions are their stamp); `reference` is the resampling rule written plainly, and
`check_against` compares an imported store with its frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from pipeline.config import BagSourceConfig
from pipeline.errors import ConfigError, SourceError
from pipeline.sources.bags import import_bags
from pipeline.store import Store

NS = 1_000_000_000
T0 = 1_600_000_000 * NS
JOINTS = [f"j{i}" for i in range(7)]
IMAGE, STATE, ACTION = "/cam/image", "/arm/joint_states", "/arm/cmd"


# ---------------------------------------------------------------------------------------------
# Writing bags


def _stores(custom: str | None = None) -> dict[bool, Any]:
    stores = {True: get_typestore(Stores.ROS1_NOETIC), False: get_typestore(Stores.ROS2_HUMBLE)}
    if custom:
        for store in stores.values():
            store.register(get_types_from_msg(custom, "my_robot_msgs/msg/ArmState"))
    return stores


def header(ts: Any, ros1: bool, stamp: int) -> Any:
    time = ts.types["builtin_interfaces/msg/Time"](sec=stamp // NS, nanosec=stamp % NS)
    extra = {"seq": 0} if ros1 else {}
    return ts.types["std_msgs/msg/Header"](stamp=time, frame_id="f", **extra)


def raw_sec_nsec(ts: Any, ros1: bool, sec: int, nsec: int) -> Any:
    time = ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    extra = {"seq": 0} if ros1 else {}
    return ts.types["std_msgs/msg/Header"](stamp=time, frame_id="f", **extra)


def pixels(index: int, shape: tuple[int, int] = (6, 8)) -> np.ndarray:
    img = np.zeros((*shape, 3), np.uint8)
    img[..., 0] = index % 256
    img[..., 1] = (7 * index) % 256
    img[..., 2] = 200
    img[0, 0] = (1, 2, 3)  # channel order shows
    return img


def image_msg(ts: Any, ros1: bool, stamp: int, rgb: np.ndarray, encoding: str = "rgb8") -> Any:
    conv = {
        "rgb8": rgb,
        "bgr8": rgb[..., ::-1],
        "rgba8": np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)]),
        "bgra8": np.dstack([rgb[..., ::-1], np.full(rgb.shape[:2], 255, np.uint8)]),
        "mono8": rgb[..., 0],
        "32FC1": rgb[..., 0].astype(np.float32),
    }[encoding]
    data = np.ascontiguousarray(conv).view(np.uint8).ravel()
    h, w = rgb.shape[:2]
    return ts.types["sensor_msgs/msg/Image"](
        header=stamp if not isinstance(stamp, int) else header(ts, ros1, stamp),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=len(data) // h if h else 0,
        data=data,
    )


def compressed_msg(ts: Any, ros1: bool, stamp: int, rgb: np.ndarray, fmt: str = "png") -> Any:
    ext = ".png" if "png" in fmt else ".jpg"
    data = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].ravel()
    return ts.types["sensor_msgs/msg/CompressedImage"](
        header=header(ts, ros1, stamp), format=fmt, data=data
    )


def joint_msg(ts: Any, ros1: bool, stamp: int, names: list[str], pos: np.ndarray) -> Any:
    return ts.types["sensor_msgs/msg/JointState"](
        header=header(ts, ros1, stamp),
        name=names,
        position=np.asarray(pos, np.float64),
        velocity=-np.asarray(pos, np.float64),
        effort=np.zeros(0),
    )


def twist_msg(ts: Any, ros1: bool, stamp: int, v: np.ndarray) -> Any:
    v3 = ts.types["geometry_msgs/msg/Vector3"]
    twist = ts.types["geometry_msgs/msg/Twist"](linear=v3(*v[:3]), angular=v3(*v[3:]))
    return ts.types["geometry_msgs/msg/TwistStamped"](header=header(ts, ros1, stamp), twist=twist)


@dataclass
class Rec:
    log: int
    topic: str
    msgtype: str
    build: Any  # (typestore, ros1) -> message


def write_bag(
    path: Path, fmt: str, recs: list[Rec], compression: str | None = None, custom: str | None = None
) -> Path:
    """Write recs with rosbags' writers: fmt ros1 | sqlite3 | mcap."""
    ros1 = fmt == "ros1"
    ts = _stores(custom)[ros1]
    writer: Any
    if ros1:
        writer = Writer1(path)
        if compression:
            writer.set_compression(getattr(Writer1.CompressionFormat, compression.upper()))
    else:
        plugin = StoragePlugin.SQLITE3 if fmt == "sqlite3" else StoragePlugin.MCAP
        writer = Writer2(path, version=9, storage_plugin=plugin)
        if compression:
            writer.set_compression(
                getattr(CompressionMode, compression.upper()), CompressionFormat.ZSTD
            )
    conns: dict[tuple[str, str], Any] = {}
    with writer:
        for rec in sorted(recs, key=lambda r: r.log):
            key = (rec.topic, rec.msgtype)
            if key not in conns:
                conns[key] = writer.add_connection(rec.topic, rec.msgtype, typestore=ts)
            msg = rec.build(ts, ros1)
            raw = (
                ts.serialize_ros1(msg, rec.msgtype) if ros1 else ts.serialize_cdr(msg, rec.msgtype)
            )
            writer.write(conns[key], rec.log, bytes(raw))
    return path


@dataclass
class Episode:
    recs: list[Rec]
    truth: dict[str, list[tuple[int, int, Any]]]  # role -> (stamp, log, value written)


def episode(
    *,
    seconds: float = 2.0,
    start: int = T0,
    cam_hz: float = 15,
    joint_hz: float = 100,
    cmd_hz: float = 50,
    lag: tuple[float, float, float] = (0.040, 0.003, 0.008),
    gap: tuple[float, float] | None = None,
    image: str = "raw",
    shape: tuple[int, int] = (6, 8),
) -> Episode:
    """Camera, joints and commands at their own rates; header stamps `lag` s behind log time."""
    recs, truth = [], {"image": [], "state": [], "action": []}
    end = start + int(seconds * NS)

    def times(hz: float) -> range:
        return range(start, end, round(NS / hz))

    for i, t in enumerate(times(cam_hz)):
        if gap and gap[0] <= (t - start) / NS < gap[1]:
            continue
        rgb = pixels(i, shape)
        if image == "raw":
            build, kind = (lambda ts, r, t=t, p=rgb: image_msg(ts, r, t, p)), "Image"
        else:
            build, kind = (
                (lambda ts, r, t=t, p=rgb: compressed_msg(ts, r, t, p, image)),
                "Compressed",
            )
        msgtype = "sensor_msgs/msg/Image" if kind == "Image" else "sensor_msgs/msg/CompressedImage"
        log = t + int(lag[0] * NS)
        recs.append(Rec(log, IMAGE, msgtype, build))
        truth["image"].append((t, log, rgb))
    for t in times(joint_hz):
        pos = (t - start) / NS + np.arange(7) / 10
        log = t + int(lag[1] * NS)
        recs.append(
            Rec(
                log,
                STATE,
                "sensor_msgs/msg/JointState",
                lambda ts, r, t=t, p=pos: joint_msg(ts, r, t, JOINTS, p),
            )
        )
        truth["state"].append((t, log, pos))
    for t in times(cmd_hz):
        v = np.array([1, 2, 3, 4, 5, 6]) * (t - start) / NS
        log = t + int(lag[2] * NS)
        recs.append(
            Rec(
                log,
                ACTION,
                "geometry_msgs/msg/TwistStamped",
                lambda ts, r, t=t, v=v: twist_msg(ts, r, t, v),
            )
        )
        truth["action"].append((t, log, v))
    return Episode(recs, truth)


def cfg(**kw: Any) -> BagSourceConfig:
    base: dict[str, Any] = dict(
        kind="bags", path="", fps=10.0, image_topic=IMAGE, state_topic=STATE, action_topic=ACTION
    )
    return BagSourceConfig(**{**base, **kw})


def reference(truth: dict[str, list[tuple[int, int, Any]]], fps: float, tol: float, clock: str):
    """The resampling rule, written plainly: latest at or before each grid time, or a gap."""
    idx = 0 if clock == "header" else 1
    seqs = {r: [(m[idx], m[2]) for m in ms] for r, ms in truth.items()}
    t0 = max(s[0][0] for s in seqs.values())
    end = max(s[-1][0] for s in seqs.values())
    frames, dropped, g = [], 0, t0
    while g <= end:
        pick = {r: [x for x in s if x[0] <= g][-1] for r, s in seqs.items()}
        if all(g - t <= tol * NS for t, _ in pick.values()):
            frames.append({r: v for r, (_, v) in pick.items()})
        else:
            dropped += 1
        g += round(NS / fps)
    return frames, dropped


def check_against(out: Path, frames: list[dict[str, Any]], key: str = "eye_in_hand_image") -> None:
    store = Store(out)
    images, state, action = store.array(key)[:], store.array("state")[:], store.array("action")[:]
    assert len(images) == len(frames)
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(images[i], f["image"])
        np.testing.assert_array_equal(state[i], f["state"].astype(np.float32))
        np.testing.assert_array_equal(action[i], f["action"].astype(np.float32))


CUSTOM = """\
std_msgs/Header header
float64[7] q
geometry_msgs/Vector3 tip
string mode
"""


def fails(paths: list[Path], out: Path, c: BagSourceConfig, match: str) -> None:
    with pytest.raises((SourceError, ConfigError), match=match):
        import_bags(c, out, inputs=paths)
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.partial-*"))
