"""Bag import: bags written here with rosbags' own writers, and real third-party bags.

Synthetic episodes encode what was written in the values (an image's red channel is its index,
joint positions are their stamp), so every imported frame is checked against a plain
re-implementation of the resampling rule on the written messages.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sqlite3
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Reader as Reader2
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from pipeline import cli
from pipeline.config import BagSourceConfig, parse_params
from pipeline.errors import ConfigError, SourceError, StoreError
from pipeline.samples import bags as bag_sample
from pipeline.samples.scene import scoop_episode
from pipeline.sources import digest, rosbag
from pipeline.sources.bag_files import find_bags
from pipeline.sources.resample import Aligner
from pipeline.sources.rosbag import bag_info, decode_image, import_bags
from pipeline.store import Store
from tests.conftest import REALDATA, needs_realdata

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


def _header(ts: Any, ros1: bool, stamp: int) -> Any:
    time = ts.types["builtin_interfaces/msg/Time"](sec=stamp // NS, nanosec=stamp % NS)
    extra = {"seq": 0} if ros1 else {}
    return ts.types["std_msgs/msg/Header"](stamp=time, frame_id="f", **extra)


def _raw_sec_nsec(ts: Any, ros1: bool, sec: int, nsec: int) -> Any:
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
        header=stamp if not isinstance(stamp, int) else _header(ts, ros1, stamp),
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
        header=_header(ts, ros1, stamp), format=fmt, data=data
    )


def joint_msg(ts: Any, ros1: bool, stamp: int, names: list[str], pos: np.ndarray) -> Any:
    return ts.types["sensor_msgs/msg/JointState"](
        header=_header(ts, ros1, stamp),
        name=names,
        position=np.asarray(pos, np.float64),
        velocity=-np.asarray(pos, np.float64),
        effort=np.zeros(0),
    )


def twist_msg(ts: Any, ros1: bool, stamp: int, v: np.ndarray) -> Any:
    v3 = ts.types["geometry_msgs/msg/Vector3"]
    twist = ts.types["geometry_msgs/msg/Twist"](linear=v3(*v[:3]), angular=v3(*v[3:]))
    return ts.types["geometry_msgs/msg/TwistStamped"](header=_header(ts, ros1, stamp), twist=twist)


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


# ---------------------------------------------------------------------------------------------
# Synthetic bags in every format


@pytest.mark.parametrize(
    ("fmt", "compression"),
    [
        ("ros1", None),
        ("ros1", "bz2"),
        ("sqlite3", None),
        ("sqlite3", "message"),
        ("mcap", "storage"),
        ("mcap", "file"),
    ],
)
def test_every_format_matches_the_resampling_rule(tmp_path, fmt, compression):
    ep = episode(gap=(0.8, 1.4))  # 15, 100 and 50 Hz; stamps behind log time; a camera gap
    name = "ep.bag" if fmt == "ros1" else "ep"
    write_bag(tmp_path / name, fmt, ep.recs, compression)
    out = tmp_path / "out.zarr"
    report = import_bags([tmp_path / name], out, cfg(tolerance=0.25))
    frames, dropped = reference(ep.truth, 10, 0.25, "header")
    assert dropped > 0 and report.episodes[0].dropped == dropped
    assert report.frames == len(frames) and report.episodes[0].clock == "header"
    check_against(out, frames)
    store = Store(out)
    assert store.attrs["source"]["kind"] == "bags"
    assert store.attrs["params"]["tolerance"] == 0.25
    assert store.attrs["import_report"]["arrays"]["state"]["fields"][0] == "j0.position"
    assert store.attrs["import_report"]["arrays"]["action"]["fields"][3] == "angular.x"


def test_header_and_log_clocks_differ_as_specified(tmp_path):
    ep = episode(lag=(0.09, 0.0, 0.045))
    write_bag(tmp_path / "ep.mcap", "mcap", ep.recs)  # a bare .mcap file: no metadata.yaml
    bag = next((tmp_path / "ep.mcap").iterdir())
    bag.rename(tmp_path / "bare.mcap")
    results = {}
    for clock in ("header", "log"):
        out = tmp_path / f"{clock}.zarr"
        report = import_bags([tmp_path / "bare.mcap"], out, cfg(clock=clock))
        frames, _ = reference(ep.truth, 10, 0.5, clock)
        check_against(out, frames)
        assert report.episodes[0].clock == clock
        results[clock] = Store(out).array("state")[:]
    assert not np.array_equal(results["header"][:5], results["log"][:5])


def test_stamps_seconds_behind_log_time_and_lazy_decoding(tmp_path, monkeypatch):
    ep = episode(seconds=3.0, lag=(2.0, 0.0, 0.5))  # the camera's stamps 2 s behind log time
    write_bag(tmp_path / "ep.bag", "ros1", ep.recs)
    decoded = []
    real = rosbag.decode_image
    monkeypatch.setattr(rosbag, "decode_image", lambda m, w: decoded.append(1) or real(m, w))
    report = import_bags([tmp_path / "ep.bag"], tmp_path / "o.zarr", cfg(fps=5))
    frames, dropped = reference(ep.truth, 5, 0.5, "header")
    check_against(tmp_path / "o.zarr", frames)
    assert report.dropped == dropped and report.episodes[0].warnings == []
    assert len(decoded) == len(frames) < len(ep.truth["image"]) / 2  # 15 Hz camera, 5 fps


def test_gap_fails_when_asked_and_writes_nothing(tmp_path):
    ep = episode(gap=(0.8, 1.4))
    write_bag(tmp_path / "ep.bag", "ros1", ep.recs)
    out = tmp_path / "out.zarr"
    with pytest.raises(SourceError, match=r"/cam/image has no message within 0.25 s.*--on-gap"):
        import_bags([tmp_path / "ep.bag"], out, cfg(tolerance=0.25, on_gap="fail"))
    assert not out.exists() and not list(tmp_path.glob(".out.zarr*"))


def test_source_folder_mixes_formats_in_natural_order(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    eps = {n: episode(seconds=1.0, start=T0 + i * 10 * NS) for i, n in enumerate(["1", "2", "10"])}
    write_bag(tmp_path / "m", "mcap", eps["1"].recs)
    next((tmp_path / "m").glob("*.mcap")).rename(src / "ep_1.mcap")  # bare mcap
    write_bag(src / "ep_2.bag", "ros1", eps["2"].recs, "lz4")
    png = episode(seconds=1.0, start=T0 + 20 * NS, image="png")  # same topic, CompressedImage
    write_bag(src / "ep_10", "sqlite3", png.recs)
    (src / "notes.txt").write_text("not a bag")
    out = tmp_path / "out.zarr"
    report = import_bags([src], out, cfg())
    store = Store(out)
    assert store.episode_names == ["ep_1", "ep_2", "ep_10"]
    frames = [
        f for ep in (eps["1"], eps["2"], png) for f in reference(ep.truth, 10, 0.5, "header")[0]
    ]
    check_against(out, frames)
    assert list(store.episode_ends) == list(np.cumsum([e.frames for e in report.episodes]))
    files = sorted(
        f.resolve() for f in [src / "ep_1.mcap", src / "ep_2.bag", *(src / "ep_10").iterdir()]
    )
    digests = [hashlib.sha256(f.read_bytes()).hexdigest() for f in files]
    whole = hashlib.sha256("".join(digests).encode()).hexdigest()
    assert store.attrs["source"]["sha256"] == whole
    ep2 = hashlib.sha256(digests[files.index((src / "ep_2.bag").resolve())].encode()).hexdigest()
    assert store.attrs["import_report"]["episodes"][1]["sha256"] == ep2
    assert [b.name for b in find_bags([src / "ep_2.bag", src / "ep_10", src / "ep_1.mcap"])] == [
        "ep_1",
        "ep_2",
        "ep_10",
    ]


def test_digests_are_cached_until_a_file_changes(tmp_path, monkeypatch):
    bag = write_bag(tmp_path / "a.bag", "ros1", episode(seconds=1.0).recs)
    first = import_bags([bag], tmp_path / "o.zarr", cfg()).sha256
    assert (
        first == hashlib.sha256(hashlib.sha256(bag.read_bytes()).hexdigest().encode()).hexdigest()
    )

    def no_child(*args, **kwargs):
        raise AssertionError("hashed again")

    monkeypatch.setattr(digest.subprocess, "Popen", no_child)
    assert import_bags([bag], tmp_path / "o.zarr", cfg(fps=5), force=True).sha256 == first
    monkeypatch.undo()
    monkeypatch.setenv("S2_CACHE_DIR", str(tmp_path / "cache"))
    data = bytearray(bag.read_bytes())
    data[-1] ^= 1  # same size; the index's last byte, harmless to the reader
    bag.write_bytes(bytes(data))
    assert import_bags([bag], tmp_path / "o.zarr", cfg(), force=True).sha256 != first


def test_wal_bag_on_a_read_only_location(tmp_path):
    ep = episode(seconds=1.0)
    bag = write_bag(tmp_path / "w", "sqlite3", ep.recs)
    db = next(bag.glob("*.db3"))
    con = sqlite3.connect(db)
    rows = con.execute("SELECT * FROM messages").fetchall()
    con.execute("DELETE FROM messages")
    con.commit()
    con.close()
    con = sqlite3.connect(db)
    con.execute("PRAGMA journal_mode=WAL")
    con.executemany("INSERT INTO messages VALUES (?, ?, ?, ?)", rows)
    con.commit()  # the messages now live only in the -wal file
    ro = tmp_path / "ro"
    ro.mkdir()
    for f in bag.iterdir():
        shutil.copy(f, ro / f.name)
    con.close()
    ro.chmod(0o555)
    try:
        with Reader2(ro) as plain:  # what rosbags alone sees
            assert sum(1 for _ in plain.messages()) == 0
        report = import_bags([ro], tmp_path / "out.zarr", cfg())
    finally:
        ro.chmod(0o755)
    check_against(tmp_path / "out.zarr", reference(ep.truth, 10, 0.5, "header")[0])
    assert report.frames > 0


def test_bad_header_stamps(tmp_path):
    ep = episode(seconds=1.0)
    zero = pixels(0)  # the first image has a zero stamp: the episode goes on log time

    def first(ts, r):
        return image_msg(ts, r, _raw_sec_nsec(ts, r, 0, 0), zero)

    ep.recs[0] = replace(ep.recs[0], build=first)
    write_bag(tmp_path / "a.bag", "ros1", ep.recs)
    with pytest.raises(SourceError, match=r"invalid header stamp 0s 0ns.*--on-bad-stamp log"):
        import_bags([tmp_path / "a.bag"], tmp_path / "x.zarr", cfg(on_bad_stamp="fail"))
    report = import_bags([tmp_path / "a.bag"], tmp_path / "x.zarr", cfg())
    assert report.episodes[0].clock == "log"
    assert report.episodes[0].warnings == [
        "/cam/image: invalid header stamp 0s 0ns: aligned on log time"
    ]
    check_against(tmp_path / "x.zarr", reference(ep.truth, 10, 0.5, "log")[0])

    ep = episode(seconds=1.0)  # a later stamp with nanosec >= 1e9: that message uses log time
    k = next(i for i, r in enumerate(ep.recs) if r.topic == STATE and r.log > T0 + NS // 2)

    def bad(ts, r):
        msg = joint_msg(ts, r, 0, JOINTS, np.zeros(7))
        return replace(msg, header=_raw_sec_nsec(ts, r, 5, 2 * NS))

    ep.recs[k] = replace(ep.recs[k], build=bad)
    write_bag(tmp_path / "b.bag", "ros1", ep.recs)
    report = import_bags([tmp_path / "b.bag"], tmp_path / "y.zarr", cfg())
    assert report.episodes[0].clock == "header"
    assert report.episodes[0].warnings == [
        "/arm/joint_states: 1 invalid header stamps replaced by log time"
    ]
    with pytest.raises(SourceError, match="invalid header stamp at log time"):
        import_bags([tmp_path / "b.bag"], tmp_path / "z.zarr", cfg(on_bad_stamp="fail"))


def test_joint_names_order_fields_and_partial_messages(tmp_path):
    recs = []
    for k in range(30):
        t = T0 + k * NS // 10
        pos = np.arange(7) + k
        order = np.random.default_rng(k).permutation(7)  # names arrive in any order
        names = [JOINTS[i] for i in order]
        recs.append(
            Rec(
                t,
                STATE,
                "sensor_msgs/msg/JointState",
                lambda ts, r, t=t, n=names, p=pos[order]: joint_msg(ts, r, t, n, p),
            )
        )
        recs.append(
            Rec(
                t + 1,
                STATE,
                "sensor_msgs/msg/JointState",
                lambda ts, r, t=t: joint_msg(ts, r, t + 1, ["gripper"], np.ones(1)),
            )
        )
        recs.append(
            Rec(
                t,
                IMAGE,
                "sensor_msgs/msg/Image",
                lambda ts, r, t=t, k=k: image_msg(ts, r, t, pixels(k)),
            )
        )
        pose = lambda ts, r, t=t, k=k: ts.types["geometry_msgs/msg/PoseStamped"](  # noqa: E731
            header=_header(ts, r, t),
            pose=ts.types["geometry_msgs/msg/Pose"](
                position=ts.types["geometry_msgs/msg/Point"](x=k, y=2.0, z=3.0),
                orientation=ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            ),
        )
        recs.append(Rec(t, "/pose", "geometry_msgs/msg/PoseStamped", pose))
    write_bag(tmp_path / "j", "mcap", recs)
    joints = ["j6", "j0", "j3"]
    c = cfg(
        fps=10,
        state_field="position+velocity",
        joint_names=joints,
        action_topic="/pose",
        clock="log",
    )
    report = import_bags([tmp_path / "j"], tmp_path / "o.zarr", c)
    store = Store(tmp_path / "o.zarr")
    state, action = store.array("state")[:], store.array("action")[:]
    k = np.arange(len(state))[:, None]
    order = np.array([6, 0, 3])
    np.testing.assert_array_equal(state, np.hstack([k + order, -(k + order)]))
    np.testing.assert_array_equal(action[:, 0], np.arange(len(state)))
    np.testing.assert_array_equal(action[0], [0, 2, 3, 0, 0, 0, 1])
    assert report.arrays["state"]["fields"] == [
        *(f"{j}.position" for j in joints),
        *(f"{j}.velocity" for j in joints),
    ]
    assert any("messages without every joint" in w for w in report.episodes[0].warnings)
    c2 = cfg(action_topic="/pose", action_field="position", state_field="position.x")
    with pytest.raises(
        SourceError, match=r"sensor_msgs/msg/JointState has no field 'position'|is not a message"
    ):
        import_bags([tmp_path / "j"], tmp_path / "p.zarr", c2)
    c3 = cfg(action_topic="/pose", action_field="speed")
    with pytest.raises(
        SourceError,
        match=r"geometry_msgs/msg/Pose has no field 'speed' \(fields: position, orientation\)",
    ):
        import_bags([tmp_path / "j"], tmp_path / "p.zarr", c3)


def test_joint_state_without_names_is_positional():
    vec = rosbag._Vector("state", None, None)
    assert list(vec._by_joint([], np.array([1.0, 2.0]))) == [1.0, 2.0]
    assert vec.joints == ["joint0", "joint1"]
    assert vec._by_joint(["a"], np.array([1.0])) is None  # named messages do not mix in


CUSTOM = """\
std_msgs/Header header
float64[7] q
geometry_msgs/Vector3 tip
string mode
"""


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_custom_message_type_embedded_in_the_bag(tmp_path, fmt):
    recs = []
    for k in range(20):
        t = T0 + k * NS // 10

        def arm(ts, r, t=t, k=k):
            v3 = ts.types["geometry_msgs/msg/Vector3"](x=k, y=-k, z=0.5)
            return ts.types["my_robot_msgs/msg/ArmState"](
                header=_header(ts, r, t), q=np.arange(7.0) * k, tip=v3, mode="teleop"
            )

        recs.append(Rec(t, "/arm/state", "my_robot_msgs/msg/ArmState", arm))
        recs.append(
            Rec(
                t,
                IMAGE,
                "sensor_msgs/msg/Image",
                lambda ts, r, t=t, k=k: image_msg(ts, r, t, pixels(k)),
            )
        )
    path = write_bag(tmp_path / ("c.bag" if fmt == "ros1" else "c"), fmt, recs, custom=CUSTOM)
    c = cfg(state_topic="/arm/state", action_topic="/arm/state", action_field="tip.x+q")
    report = import_bags([path], tmp_path / "o.zarr", c)
    store = Store(tmp_path / "o.zarr")
    k = np.arange(store.n_frames)[:, None]
    np.testing.assert_array_equal(
        store.array("state")[:], np.hstack([np.arange(7) * k, k, -k, k * 0 + 0.5])
    )
    np.testing.assert_array_equal(store.array("action")[:], np.hstack([k, np.arange(7) * k]))
    assert report.arrays["state"]["fields"][-3:] == ["tip.x", "tip.y", "tip.z"]


def test_images_of_every_encoding_decode_to_rgb():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    rgb = pixels(3)
    for enc in ("rgb8", "bgr8", "rgba8", "bgra8"):
        np.testing.assert_array_equal(decode_image(image_msg(ts, False, T0, rgb, enc), "t"), rgb)
    mono = decode_image(image_msg(ts, False, T0, rgb, "mono8"), "t")
    np.testing.assert_array_equal(mono, np.repeat(rgb[..., :1], 3, axis=2))
    for fmt in ("png", "rgb8; png compressed bgr8"):
        np.testing.assert_array_equal(
            decode_image(compressed_msg(ts, False, T0, rgb, fmt), "t"), rgb
        )
    smooth = np.zeros((32, 48, 3), np.uint8)
    smooth[..., 0], smooth[..., 1], smooth[..., 2] = 220, np.arange(48) * 4, 30
    for fmt in ("jpeg", "jpg", "rgb8; jpeg compressed bgr8"):
        img = decode_image(compressed_msg(ts, False, T0, smooth, fmt), "t")
        assert np.abs(img.astype(int) - smooth).mean() < 3
    grey = ts.types["sensor_msgs/msg/CompressedImage"](
        header=_header(ts, False, T0), format="jpeg", data=cv2.imencode(".jpg", smooth[..., 1])[1]
    )
    assert decode_image(grey, "t").shape == (32, 48, 3)
    padded = image_msg(ts, False, T0, rgb)  # rows padded to 32 bytes
    rows = np.zeros((6, 32), np.uint8)
    rows[:, :24] = rgb.reshape(6, 24)
    padded = replace(padded, step=32, data=rows.ravel())
    np.testing.assert_array_equal(decode_image(padded, "t"), rgb)
    with pytest.raises(SourceError, match="unsupported image encoding '32FC1'"):
        decode_image(image_msg(ts, False, T0, rgb, "32FC1"), "t")
    broken = replace(compressed_msg(ts, False, T0, rgb), data=np.zeros(10, np.uint8))
    with pytest.raises(SourceError, match="cannot decode a CompressedImage of format 'png'"):
        decode_image(broken, "t")


def test_size_resizes_and_mixed_sizes_need_it(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_bag(src / "a.bag", "ros1", episode(seconds=1.0, shape=(6, 8)).recs)
    write_bag(src / "b.bag", "ros1", episode(seconds=1.0, shape=(12, 16)).recs)
    with pytest.raises(SourceError, match=r"an image is 12x16, earlier ones were 6x8; pass --size"):
        import_bags([src], tmp_path / "o.zarr", cfg())
    import_bags([src], tmp_path / "o.zarr", cfg(size="3x4"))
    assert Store(tmp_path / "o.zarr").array("eye_in_hand_image").shape[1:] == (3, 4, 3)


# ---------------------------------------------------------------------------------------------
# Bad input: a clear error and nothing written


def _fails(paths: list[Path], out: Path, c: BagSourceConfig, match: str) -> None:
    with pytest.raises((SourceError, ConfigError), match=match):
        import_bags(paths, out, c)
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.partial-*"))


def test_bad_input_fails_clearly_and_writes_nothing(tmp_path):
    ep = episode(seconds=1.0)
    good = write_bag(tmp_path / "good.bag", "ros1", ep.recs)
    out = tmp_path / "out.zarr"
    _fails(
        [good],
        out,
        cfg(image_topic="/nope"),
        r"no topic '/nope' \(image_topic\); its topics: "
        r"/arm/cmd \(geometry_msgs/msg/TwistStamped\)",
    )
    _fails([good], out, cfg(action_topic=None), "no action topic.*--action-topic")
    _fails(
        [good],
        out,
        cfg(image_topic=ACTION),
        "carries geometry_msgs/msg/TwistStamped, not sensor_msgs/Image",
    )
    _fails([good], out, cfg(size="big"), "expected HxW")
    _fails([good], out, cfg(fps=0), "fps is 0.0; it must be between 0.001 and 10000.0")
    _fails([tmp_path / "missing.bag"], out, cfg(), "missing.bag: not found")
    (tmp_path / "notes.txt").write_text("x")
    _fails([tmp_path / "notes.txt"], out, cfg(), "not a bag")
    empty = tmp_path / "empty"
    empty.mkdir()
    _fails([empty], out, cfg(), "no bags in this folder")

    float_img = [
        Rec(
            r.log,
            r.topic,
            r.msgtype,
            (lambda ts, rr, t=r.log: image_msg(ts, rr, t, pixels(1), "32FC1")),
        )
        if r.topic == IMAGE
        else r
        for r in ep.recs
    ]
    bad = write_bag(tmp_path / "float.bag", "ros1", float_img)
    _fails([good, bad], out, cfg(), "unsupported image encoding '32FC1'")

    late = episode(seconds=1.0)
    late.recs = [r for r in late.recs if r.topic != ACTION] + [
        replace(
            r,
            log=r.log + 3 * NS,
            build=lambda ts, rr, t=r.log + 3 * NS: twist_msg(ts, rr, t, np.ones(6)),
        )
        for r in late.recs
        if r.topic == ACTION
    ]
    apart = write_bag(tmp_path / "apart.bag", "ros1", late.recs)
    _fails([apart], out, cfg(), "the streams never overlap: /cam/image ends")

    with Writer1(tmp_path / "nomsg.bag") as w:  # topics declared, nothing recorded
        for topic, msgtype in [
            (IMAGE, "sensor_msgs/msg/Image"),
            (ACTION, "geometry_msgs/msg/TwistStamped"),
        ]:
            w.add_connection(topic, msgtype, typestore=get_typestore(Stores.ROS1_NOETIC))
    _fails([tmp_path / "nomsg.bag"], out, cfg(state_topic=None), "/cam/image has no messages")

    nometa = tmp_path / "src" / "nometa"
    write_bag(nometa, "sqlite3", ep.recs)
    (nometa / "metadata.yaml").unlink()  # inside a source folder: read the .db3 directly
    report = import_bags([tmp_path / "src"], out, cfg())
    assert report.episodes[0].warnings[0] == "no metadata.yaml: read the storage files"
    with pytest.raises(StoreError, match="already exists"):
        import_bags([tmp_path / "src"], out, cfg())


@pytest.mark.parametrize(
    ("fmt", "hint"), [("ros1", "rosbag reindex"), ("sqlite3", "damaged"), ("mcap", "mcap recover")]
)
def test_truncated_bags(tmp_path, fmt, hint):
    ep = episode(seconds=1.0)
    path = write_bag(tmp_path / ("t.bag" if fmt == "ros1" else "t"), fmt, ep.recs)
    f = path if fmt == "ros1" else next(p for p in path.iterdir() if p.name != "metadata.yaml")
    data = f.read_bytes()
    f.write_bytes(data[: len(data) * 2 // 3])
    _fails(
        [path], tmp_path / "o.zarr", cfg(), f"t.*(cannot read|damaged).*{hint}|damaged or truncated"
    )


# ---------------------------------------------------------------------------------------------
# The resampler alone


def test_aligner_memory_stays_bounded_by_the_grid():
    al = Aligner(["a", "b"], t0=0, period=NS // 10, tolerance=NS // 4)
    frames, peak = 0, 0
    for k in range(20_000):  # 'a' at 200 Hz for 100 s; 'b' stops after 1 s
        t = k * NS // 200
        frames += len(al.push("a", t, t, k))
        if k % 20 == 0 and t < NS:
            frames += len(al.push("b", t, t, k))
        peak = max(peak, len(al.hist["a"]), len(al.hist["b"]))
    frames += len(al.finish())
    assert peak <= 4
    # b's last sample is at 0.9 s: grid times 0.0 .. 1.1 s are valid, the rest of 100 s stale
    assert frames == 12 and al.dropped == 1000 - 12


def test_aligner_drops_only_confirmed_gaps_and_counts_disorder():
    al = Aligner(["a", "b"], t0=0, period=10, tolerance=15)
    out = []
    for t in range(0, 100, 5):
        out += al.push("a", t, t, t)
        if t < 30 or t >= 70:
            out += al.push("b", t, t, t)
    out += al.push("b", 1, 200, "old")  # backwards on its own clock: ignored
    out += al.finish()
    assert [g for g, _ in out] == [0, 10, 20, 30, 40, 70, 80, 90]
    assert al.dropped == 2 and al.backwards["b"] == 1


# ---------------------------------------------------------------------------------------------
# Sample bags and the command line


def test_sample_bags_import_like_the_scene(tmp_path):
    paths = bag_sample.write_sample_bags(tmp_path / "raw", "cereal", episodes=3, seed=4)
    assert [p.name for p in paths] == ["episode_0.bag", "episode_1", "episode_2"]
    assert next(paths[1].glob("*.db3")) and next(paths[2].glob("*.mcap"))
    c = cfg(
        image_topic=bag_sample.IMAGE_TOPIC,
        state_topic=bag_sample.STATE_TOPIC,
        action_topic=bag_sample.ACTION_TOPIC,
    )
    report = import_bags([tmp_path / "raw"], tmp_path / "o.zarr", c)
    store = Store(tmp_path / "o.zarr")
    assert store.array("state").shape[1] == 7 and store.array("action").shape[1] == 6
    for i, e in enumerate(report.episodes):
        steps = int(np.random.default_rng([4, i]).integers(80, 101))
        scene = list(scoop_episode("cereal", steps, 4000 + i))
        assert e.frames == (steps * 50 - 10) // 100 + 1 and e.dropped == 0 and e.clock == "header"
        sl = store.episode_slice(i)
        action, state = store.array("action")[sl], store.array("state")[sl]
        images = store.array("eye_in_hand_image")[sl]
        for k in range(e.frames):
            s = scene[2 * k]
            np.testing.assert_allclose(action[k], s.action[:6], rtol=0, atol=1e-6)
            np.testing.assert_allclose(state[k], bag_sample.joint_positions(s.eef_pos), atol=1e-5)
            diff = np.abs(images[k].astype(int) - s.images["robot0_eye_in_hand"]).mean()
            # Odd episodes are JPEG (quality 90): about 4.4 grey levels off on this scene's
            # checked cloth and dotted bowls.
            assert diff == 0 if i % 2 == 0 else diff < 6
    with pytest.raises(StoreError, match="already exists; pass --force"):
        bag_sample.write_sample_bags(tmp_path / "raw", "rice", episodes=1)
    assert len(bag_sample.write_sample_bags(tmp_path / "raw", "rice", 1, force=True)) == 1
    names = sorted(p.name for p in (tmp_path / "raw").iterdir())
    assert names == [bag_sample.MARKER, "episode_0.bag"]
    (tmp_path / "raw" / "mine.bag").write_bytes(b"a bag the user put there")
    with pytest.raises(StoreError, match=r"holding \.s2-sample-bags\.json, episode_0\.bag, mine"):
        bag_sample.write_sample_bags(tmp_path / "raw", "rice", 1, force=True)
    assert (tmp_path / "raw" / "mine.bag").exists()


def test_cli_sample_info_import(tmp_path, capsys):
    raw, out = tmp_path / "raw", tmp_path / "o.zarr"
    assert cli.main(["sample", "bags", str(raw), "--episodes", "2", "--seed", "1"]) == 0
    assert cli.main(["bags", "info", str(raw), "--json"]) == 0
    infos = json.loads(capsys.readouterr().out.split("\n", 1)[1])
    assert [i["format"] for i in infos] == ["ros1", "ros2 sqlite3"]
    cam = next(t for t in infos[1]["topics"] if t["topic"] == bag_sample.IMAGE_TOPIC)
    assert cam["type"] == "sensor_msgs/msg/CompressedImage" and abs(cam["rate_hz"] - 10) < 0.5
    assert 0.01 < cam["stamp_lag_s"] < 0.05 and cam["image"].endswith("128x128")
    args = [
        "import",
        "bags",
        str(raw),
        str(out),
        "--fps",
        "5",
        "--image-topic",
        bag_sample.IMAGE_TOPIC,
    ]
    args += ["--state-topic", bag_sample.STATE_TOPIC, "--action-topic", bag_sample.ACTION_TOPIC]
    assert cli.main([*args, "--size", "64x64", "--joint-names", "panda_joint2,panda_joint1"]) == 0
    store = Store(out)
    assert store.array("state").shape[1:] == (2,) and store.array("eye_in_hand_image").shape[
        1:
    ] == (64, 64, 3)
    assert store.attrs["params"]["joint_names"] == ["panda_joint2", "panda_joint1"]
    capsys.readouterr()
    assert cli.main([*args, "--force", "--action-field", "torque"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "has no field 'torque'" in err


def test_params_section_builds_the_config():
    params = parse_params(
        {
            "sources": {
                "franka": {
                    "kind": "bags",
                    "path": "data/raw/franka",
                    "fps": 10,
                    "image_topic": "/camera/color/image_raw",
                    "action_topic": "/servo/ee_velocity_cmd",
                    "joint_names": ["a", "b"],
                    "size": "96x128",
                }
            }
        }
    )
    c = params.sources["franka"]
    assert isinstance(c, BagSourceConfig) and c.fps == 10.0 and c.image_key == "eye_in_hand_image"
    rosbag.check_config(c)


# ---------------------------------------------------------------------------------------------
# Real third-party bags (../shared/realdata, see PROVENANCE.md)


def _real(*parts: str) -> Path:
    return REALDATA.joinpath(*parts)


@needs_realdata
def test_real_rerun_mcap_rgb8_and_jpeg(tmp_path):
    bag = _real("ros2_mcap", "rerun_rosbag2_2025_09_10-13_03_56_0.mcap")
    topics = ("/image", "/compressed_image", "/joint_state")
    with AnyReader([bag]) as r:
        msgs = {}
        for c, _, raw in r.messages():
            if c.topic in topics and c.topic not in msgs:  # the first of each
                msgs[c.topic] = r.deserialize(raw, c.msgtype)
    expected = {
        "/image": np.asarray(msgs["/image"].data).reshape(480, 640, 3),
        "/compressed_image": cv2.imdecode(msgs["/compressed_image"].data, cv2.IMREAD_COLOR)[
            ..., ::-1
        ],
    }
    for topic, pixels_ in expected.items():
        out = tmp_path / f"{topic[1:]}.zarr"
        c = cfg(image_topic=topic, state_topic=None, action_topic="/joint_state", tolerance=5)
        report = import_bags([bag], out, c)
        # one image, 15 joint states: the image is the latest at every grid time
        assert report.frames == 15 and report.episodes[0].clock == "header"
        store = Store(out)
        assert store.array("eye_in_hand_image").shape == (15, 480, 640, 3)
        np.testing.assert_array_equal(store.array("eye_in_hand_image")[14], pixels_)
    action = Store(tmp_path / "image.zarr").array("action")[:]
    np.testing.assert_array_equal(action[0], msgs["/joint_state"].position.astype(np.float32))


@needs_realdata
@pytest.mark.parametrize(
    ("name", "topic", "shape"),
    [
        ("fiducials_aruco_images.bag", "/raspicam_node/image/compressed", (960, 1280)),
        ("fiducials_board_611.bag", "/raspicam_node/camera/image/compressed", (720, 1280)),
    ],
)
def test_real_fiducials_jpg(tmp_path, name, topic, shape):
    bag = _real("ros1", name)
    info = {t["topic"]: t for t in bag_info([bag])[0]["topics"]}
    info_topic = next(t for t in info if t.endswith("image/compressed"))
    assert info[info_topic]["image"] == f"jpg {shape[1]}x{shape[0]}"
    cam_info = next(t for t in info if t.endswith("camera_info"))
    c = cfg(
        image_topic=topic,
        state_topic=None,
        action_topic=cam_info,
        action_field="K",
        size="60x80",
        tolerance=1,
    )
    report = import_bags([bag], tmp_path / "o.zarr", c)
    store = Store(tmp_path / "o.zarr")
    assert store.array("eye_in_hand_image").shape[1:] == (60, 80, 3)
    assert report.arrays["action"]["fields"][0] == "K[0]" and store.array("action")[0, 8] == 1.0
    img = store.array("eye_in_hand_image")[0].astype(int)
    assert img.std() > 10  # a real picture, not a blank


@needs_realdata
def test_real_ros_numpy_rgb8_and_png(tmp_path):
    bag = _real("ros1", "ros_numpy_test.bag")
    with AnyReader([bag]) as r:
        msgs = {c.topic: r.deserialize(raw, c.msgtype) for c, _, raw in r.messages()}
    c = cfg(image_topic="/image", state_topic="/vector3", action_topic="/pose", tolerance=1)
    report = import_bags([bag], tmp_path / "a.zarr", c)
    assert report.frames == 1 and report.episodes[0].clock == "log"
    assert any("invalid header stamp 0s 0ns" in w for w in report.episodes[0].warnings)
    img = Store(tmp_path / "a.zarr").array("eye_in_hand_image")[0]
    np.testing.assert_array_equal(img, np.asarray(msgs["/image"].data).reshape(240, 360, 3))
    c = cfg(image_topic="/compressedimage", state_topic=None, action_topic="/point", tolerance=1)
    import_bags([bag], tmp_path / "b.zarr", c)
    png = cv2.imdecode(np.asarray(msgs["/compressedimage"].data), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(
        Store(tmp_path / "b.zarr").array("eye_in_hand_image")[0], png[..., ::-1]
    )
    p = msgs["/point"]
    np.testing.assert_array_equal(
        Store(tmp_path / "b.zarr").array("action")[0], np.float32([p.x, p.y, p.z])
    )
    with pytest.raises(SourceError, match="invalid header stamp"):
        import_bags([bag], tmp_path / "c.zarr", replace(c, on_bad_stamp="fail"))


@needs_realdata
def test_real_kuka_joint_states_and_compressed_chunks(tmp_path):
    kuka = bag_info([_real("ros1", "kuka_lwr_joint_states.bag")])[0]
    js = kuka["topics"][0]
    assert (js["topic"], js["count"]) == ("/joint_states", 4101)
    assert 99 < js["rate_hz"] < 101 and 40 < kuka["duration_s"] < 42 and js["stamp_lag_s"] < 0.01
    with AnyReader([_real("ros1", "kuka_lwr_joint_states.bag")]) as r:
        vec = rosbag._Vector("state", "position+velocity", None)
        conn = r.connections[0]
        leaves = vec.plan(r.typestore.fielddefs, conn.msgtype, "kuka")
        raw = next(r.messages())[2]
        values = vec.extract(r.deserialize(raw, conn.msgtype), leaves)
    assert values is not None and len(values) == 14 and vec.joints[0] == "lwr_arm_0_joint"
    _fails(
        [_real("ros1", "kuka_lwr_joint_states.bag")],
        tmp_path / "k.zarr",
        cfg(),
        r"no topic '/cam/image'.*/joint_states \(sensor_msgs/msg/JointState\)",
    )
    infos = bag_info(
        [_real("ros1", f"rosbagjs_example-{k}.bag") for k in ("lz4", "bz2", "unsorted-chunks")]
    )
    counts = [{t["topic"]: t["count"] for t in i["topics"]} for i in infos]
    assert counts[0] == counts[1] and sum(counts[0].values()) == 8647
    assert counts[0]["/turtle1/cmd_vel"] == 357 and counts[2] == {"foo": 3}
    assert infos[2]["topics"][0]["rate_hz"] == pytest.approx(1.0, abs=1e-6)


@needs_realdata
def test_real_custom_types_talker_bare_db3_and_idl(tmp_path):
    for storage in ("ros2_sqlite3", "ros2_mcap"):
        path = _real(storage, "rosbag2_cdr_test")
        info = {t["topic"]: t for t in bag_info([path])[0]["topics"]}
        assert (
            info["/test_topic"]["type"] == "test_msgs/msg/BasicTypes"
            and info["/test_topic"]["count"] == 3
        )
        assert info["/array_topic"]["count"] == 4
        with AnyReader([next(path.glob("cdr_test_0.*"))]) as r:
            conn = next(c for c in r.connections if c.topic == "/test_topic")
            vec = rosbag._Vector("state", "int32_value+float64_value", None)
            leaves = vec.plan(r.typestore.fielddefs, conn.msgtype, "cdr")
            msg = r.deserialize(next(r.messages([conn]))[2], conn.msgtype)
            np.testing.assert_array_equal(vec.extract(msg, leaves), [123, 0.0])
    talker = _real("ros2_sqlite3", "rosbag2_talker")
    info = {t["topic"]: t["count"] for t in bag_info([talker])[0]["topics"]}
    assert info == {"/parameter_events": 0, "/rosout": 10, "/topic": 10}
    with Reader2(talker) as plain:  # through metadata.yaml, QoS mismatch: nothing at all
        assert sum(1 for _ in plain.messages()) == 0
    _fails(
        [talker],
        tmp_path / "t.zarr",
        cfg(image_topic="/parameter_events"),
        "/parameter_events has no messages",
    )
    _fails(
        [talker],
        tmp_path / "t.zarr",
        cfg(image_topic="/topic", state_topic=None, action_topic="/rosout"),
        "carries std_msgs/msg/String",
    )
    bare = _real("ros2_sqlite3", "fiducials_aruco_transforms_bare")
    assert bag_info([bare])[0]["topics"][0]["count"] == 1
    _fails(
        [bare],
        tmp_path / "b.zarr",
        cfg(
            image_topic="/fiducial_transforms",
            state_topic=None,
            action_topic="/fiducial_transforms",
        ),
        "fiducial_msgs/msg/FiducialTransformArray, whose definition is neither in the bag "
        "nor a standard ROS 2 type",
    )
    idl = _real("ros2_mcap", "event_camera_test_events_2")
    _fails(
        [idl],
        tmp_path / "i.zarr",
        cfg(),
        "event_camera_msgs/msg/EventPacket is ROS 2 IDL that rosbags cannot parse",
    )
    assert cli.main(["bags", "info", str(idl)]) == 2
    ros1_custom = _real("ros1", "event_camera_test_events_1.bag")  # type defined only in the bag
    events = bag_info([ros1_custom])[0]["topics"][0]
    assert (events["type"], events["count"], events["header"]) == (
        "event_camera_msgs/msg/EventPacket",
        517,
        True,
    )
    c = cfg(
        image_topic="/event_camera/events", state_topic=None, action_topic="/event_camera/events"
    )
    _fails(
        [ros1_custom],
        tmp_path / "e.zarr",
        c,
        "carries event_camera_msgs/msg/EventPacket, not sensor_msgs/Image",
    )
    c = cfg(image_topic="/x", state_topic="/event_camera/events", state_field="width+height")
    _fails([ros1_custom], tmp_path / "e.zarr", c, "no topic '/x'")


@needs_realdata
def test_real_ros2bag_tools_invalid_nanosec(tmp_path):
    bag = _real("ros2_sqlite3", "ros2bag_tools_images.bag")  # a ROS 2 folder named *.bag
    info = bag_info([bag])[0]["topics"][0]
    assert info["bad_stamps"] == 3 and info["image"] == "mono8 2x2"
    c = cfg(
        fps=1,
        image_topic="/image",
        state_topic=None,
        action_topic="/image",
        action_field="height+width",
    )
    report = import_bags([bag], tmp_path / "o.zarr", c)
    assert report.frames == 3 and report.episodes[0].clock == "log"
    img = Store(tmp_path / "o.zarr").array("eye_in_hand_image")[:]
    assert (img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all()
    np.testing.assert_array_equal(Store(tmp_path / "o.zarr").array("action")[:], [[2, 2]] * 3)
    _fails([bag], tmp_path / "x.zarr", replace(c, on_bad_stamp="fail"), "invalid header stamp")
