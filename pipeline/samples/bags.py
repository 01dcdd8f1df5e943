"""Synthetic teleoperation bags: the scooping scene recorded as a Franka setup would record it.

Each episode is one bag with a wrist camera at 10 Hz, 7-joint states at 100 Hz and end-effector
velocity commands at 50 Hz, header stamps a few milliseconds behind log time and a little jitter,
like a real recorder. Formats rotate over ROS1 `.bag`, ROS2 sqlite3 and ROS2 mcap folders, and
images alternate between raw rgb8 and JPEG on the same topic, so one source exercises every path
of the importer. The scene runs at its own 20 Hz (pipeline.samples.scene): the camera shows every
other step and a command holds until the next step, as a teleoperation loop does.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from pipeline.config import SampleBagsConfig, flag, parse_section
from pipeline.errors import StoreError, write_failure
from pipeline.samples.scene import FPS, scoop_episode
from pipeline.store.outputs import claim_output

IMAGE_TOPIC = "/camera/color/image_raw"
STATE_TOPIC = "/franka/joint_states"
ACTION_TOPIC = "/servo/ee_velocity_cmd"
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
CAMERA_HZ, JOINT_HZ, COMMAND_HZ = 10.0, 100.0, 50.0
FORMATS = ("ros1", "sqlite3", "mcap")
MARKER = ".s2-sample-bags.json"  # what the folder holds; hidden, so not taken for a bag
# A made-up but smooth arm: joint angles as an affine map of the spoon tip position.
_Q0 = np.array([0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.8])
_W = np.array(
    [
        [1.5, 2.0, 0.0],
        [0.0, 3.0, -2.0],
        [0.8, 0.0, 0.5],
        [0.0, -2.5, 3.0],
        [-0.5, 0.4, 0.0],
        [0.0, 1.0, 2.0],
        [1.0, 0.0, 0.0],
    ]
)
_NS = 1_000_000_000
_TYPES = {
    IMAGE_TOPIC: "sensor_msgs/msg/Image",
    STATE_TOPIC: "sensor_msgs/msg/JointState",
    ACTION_TOPIC: "geometry_msgs/msg/TwistStamped",
}


def joint_positions(eef_pos: np.ndarray) -> np.ndarray:
    """The 7 joint angles the sample arm has with its spoon tip at `eef_pos` (..., 3)."""
    return _Q0 + eef_pos @ _W.T


def sample_format(index: int) -> tuple[str, bool]:
    """(storage format, JPEG images?) of episode `index`."""
    return FORMATS[index % 3], index % 2 == 1


def write_sample_bags(
    out_dir: Path, instance: str = "rice", episodes: int = 6, seed: int = 0, force: bool = False
) -> list[Path]:
    """Write `episodes` scooping episodes of `instance` as bags in `out_dir`; return their paths.

    The folder is written whole into a partial sibling and renamed into place, with a note
    (`MARKER`) listing what it holds: `--force` replaces only such a folder. A write that fails
    (a full disk) names the bag and leaves nothing. The numbers are bounded as
    `SampleBagsConfig` says.
    """
    out_dir = Path(out_dir)
    given = {"episodes": episodes, "seed": seed}
    parse_section(SampleBagsConfig, given, "s2 sample bags", label=flag)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    names = []
    with claim_output(
        out_dir, force=force, owned=is_sample_folder, what="folder of sample bags"
    ) as claim:
        claim.tmp.mkdir()
        for i in range(episodes):
            fmt, jpeg = sample_format(i)
            name = f"episode_{i}.bag" if fmt == "ros1" else f"episode_{i}"
            rng = np.random.default_rng([seed, i])
            steps = int(rng.integers(80, 101))
            start = (1_700_000_000 + 1000 * (seed % 1000) + 100 * i) * _NS
            records = _records(instance, steps, seed * 1000 + i, start, jpeg, rng)
            with _writing(out_dir / name, "the sample bag"):
                _write(claim.tmp / name, fmt, sorted(records, key=lambda r: (r[0], r[1])))
            names.append(name)
        note = {"written_by": "s2 sample bags", "instance": instance, "seed": seed, "bags": names}
        with _writing(out_dir / MARKER, "the folder's note"):
            (claim.tmp / MARKER).write_text(json.dumps(note, indent=1) + "\n")
        claim.commit()
    return [out_dir / n for n in names]


@contextmanager
def _writing(path: Path, what: str) -> Iterator[None]:
    """A write that fails (a full disk, a file size limit; rosbags' SQLite says "database or
    disk is full") as one line naming `path`, where the user will look for it."""
    try:
        yield
    except (OSError, sqlite3.Error) as exc:
        why = write_failure(exc)
        raise StoreError(f"{path}: cannot write {what}, so nothing was written: {why}") from None


def is_sample_folder(path: Path) -> bool:
    """A folder `write_sample_bags` wrote, holding nothing else: what `--force` may replace."""
    try:
        listed = set(json.loads((path / MARKER).read_text())["bags"]) | {MARKER}
        return {p.name for p in path.iterdir()} <= listed
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _records(
    instance: str, steps: int, seed: int, start: int, jpeg: bool, rng: np.random.Generator
) -> Iterator[tuple[int, str, int, dict[str, Any]]]:
    """(log time, topic, header stamp, content) for every message of one episode."""
    frames = list(scoop_episode(instance, steps, seed, cameras=["robot0_eye_in_hand"]))
    step_ns = round(_NS / FPS)
    end = start + steps * step_ns
    pos = np.stack([f.eef_pos for f in frames]).astype(np.float64)
    times = start + step_ns * np.arange(steps)
    for k in range(0, steps, round(FPS / CAMERA_HZ)):
        img = frames[k].images["robot0_eye_in_hand"]
        yield _log(times[k], 0.030, rng), IMAGE_TOPIC, int(times[k]), {"image": img, "jpeg": jpeg}
    for t in range(start, end, round(_NS / JOINT_HZ)):
        p = np.array([np.interp(t, times, pos[:, j]) for j in range(3)])
        k = min(steps - 1, (t - start) // step_ns)
        vel = frames[k].action[:3].astype(np.float64)
        q, dq = joint_positions(p), _W @ vel
        yield _log(t, 0.002, rng), STATE_TOPIC, t, {"position": q, "velocity": dq}
    for t in range(start, end, round(_NS / COMMAND_HZ)):
        k = min(steps - 1, (t - start) // step_ns)
        yield _log(t, 0.004, rng), ACTION_TOPIC, t, {"twist": frames[k].action[:6]}


def _log(stamp: int, delay: float, rng: np.random.Generator) -> int:
    """Log (receive) time: the stamp plus a transport delay with a little jitter."""
    return int(stamp + round(_NS * delay * (1 + 0.2 * rng.standard_normal())))


class _Messages:
    """Builds and serializes the sample's messages for one typestore (ROS1 or ROS2)."""

    def __init__(self, store: Typestore, ros1: bool) -> None:
        self.store, self.ros1 = store, ros1
        self.t = store.types

    def header(self, stamp: int, frame: str) -> Any:
        time = self.t["builtin_interfaces/msg/Time"](sec=stamp // _NS, nanosec=stamp % _NS)
        if self.ros1:
            return self.t["std_msgs/msg/Header"](seq=0, stamp=time, frame_id=frame)
        return self.t["std_msgs/msg/Header"](stamp=time, frame_id=frame)

    def build(self, topic: str, stamp: int, c: dict[str, Any]) -> tuple[str, Any]:
        t = self.t
        if topic == IMAGE_TOPIC and c["jpeg"]:
            bgr = cv2.cvtColor(c["image"], cv2.COLOR_RGB2BGR)
            data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].ravel()
            msg = t["sensor_msgs/msg/CompressedImage"](
                header=self.header(stamp, "wrist_camera"),
                format="rgb8; jpeg compressed bgr8",
                data=data,
            )
            return "sensor_msgs/msg/CompressedImage", msg
        if topic == IMAGE_TOPIC:
            h, w, _ = c["image"].shape
            msg = t["sensor_msgs/msg/Image"](
                header=self.header(stamp, "wrist_camera"),
                height=h,
                width=w,
                encoding="rgb8",
                is_bigendian=0,
                step=w * 3,
                data=c["image"].ravel(),
            )
            return _TYPES[topic], msg
        if topic == STATE_TOPIC:
            msg = t["sensor_msgs/msg/JointState"](
                header=self.header(stamp, "panda_link0"),
                name=JOINTS,
                position=c["position"],
                velocity=c["velocity"],
                effort=np.zeros(0),
            )
            return _TYPES[topic], msg
        v3 = t["geometry_msgs/msg/Vector3"]
        lin, ang = c["twist"][:3].astype(np.float64), c["twist"][3:6].astype(np.float64)
        twist = t["geometry_msgs/msg/Twist"](linear=v3(*lin), angular=v3(*ang))
        msg = t["geometry_msgs/msg/TwistStamped"](
            header=self.header(stamp, "panda_hand"), twist=twist
        )
        return _TYPES[topic], msg

    def serialize(self, msg: Any, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.store.serialize_ros1(msg, msgtype))
        return bytes(self.store.serialize_cdr(msg, msgtype))


def _write(path: Path, fmt: str, records: list[tuple[int, str, int, dict[str, Any]]]) -> None:
    """Write one bag with rosbags' own writers; connections are added on first use."""
    ros1 = fmt == "ros1"
    msgs = _Messages(get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE), ros1)
    writer: Any
    if ros1:
        writer = Writer1(path)
        writer.set_compression(Writer1.CompressionFormat.LZ4)
    else:
        plugin = StoragePlugin.SQLITE3 if fmt == "sqlite3" else StoragePlugin.MCAP
        writer = Writer2(path, version=9, storage_plugin=plugin)
        mode = CompressionMode.MESSAGE if fmt == "sqlite3" else CompressionMode.STORAGE
        writer.set_compression(mode, CompressionFormat.ZSTD)
    conns: dict[tuple[str, str], Any] = {}
    with writer:
        for log_time, topic, stamp, content in records:
            msgtype, msg = msgs.build(topic, stamp, content)
            if (topic, msgtype) not in conns:
                conns[topic, msgtype] = writer.add_connection(topic, msgtype, typestore=msgs.store)
            writer.write(conns[topic, msgtype], log_time, msgs.serialize(msg, msgtype))
