"""Bag import: message fields as vectors (joint order, custom types) and images as RGB."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from pipeline.errors import SourceError
from pipeline.sources.bags import decode_image, import_bags
from pipeline.sources.bags.fields import Vector
from pipeline.store import Store
from tests.sources.bag_helpers import (
    CUSTOM,
    IMAGE,
    JOINTS,
    NS,
    STATE,
    T0,
    Rec,
    cfg,
    compressed_msg,
    episode,
    header,
    image_msg,
    joint_msg,
    pixels,
    write_bag,
)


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
            header=header(ts, r, t),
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
    report = import_bags(c, tmp_path / "o.zarr", inputs=[tmp_path / "j"])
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
        import_bags(c2, tmp_path / "p.zarr", inputs=[tmp_path / "j"])
    c3 = cfg(action_topic="/pose", action_field="speed")
    with pytest.raises(
        SourceError,
        match=r"geometry_msgs/msg/Pose has no field 'speed' \(fields: position, orientation\)",
    ):
        import_bags(c3, tmp_path / "p.zarr", inputs=[tmp_path / "j"])


def test_joint_state_names_that_cannot_order_values_are_refused():
    with pytest.raises(SourceError, match=r"^w: a JointState message lists no joint names"):
        Vector("state", None, None)._by_joint([], np.array([1.0, 2.0]), "w")
    with pytest.raises(SourceError, match=r"names the joint 'a' twice"):
        Vector("state", None, None)._by_joint(["a", "b", "a"], np.zeros(3), "w")
    with pytest.raises(SourceError, match=r"an empty joint name \(\['a', ' '\]\)"):
        Vector("state", None, None)._by_joint(["a", " "], np.zeros(2), "w")
    # joint_names names the joints of unnamed messages, in the order they are published
    vec = Vector("state", None, ["b", "a"])
    assert list(vec._by_joint([], np.array([1.0, 2.0]), "w")) == [1.0, 2.0]
    assert list(vec._by_joint(["a", "b"], np.array([1.0, 2.0]), "w")) == [2.0, 1.0]
    assert vec._by_joint([], np.array([1.0]), "w") is None  # one value for two joints: skipped


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_custom_message_type_embedded_in_the_bag(tmp_path, fmt):
    recs = []
    for k in range(20):
        t = T0 + k * NS // 10

        def arm(ts, r, t=t, k=k):
            v3 = ts.types["geometry_msgs/msg/Vector3"](x=k, y=-k, z=0.5)
            return ts.types["my_robot_msgs/msg/ArmState"](
                header=header(ts, r, t), q=np.arange(7.0) * k, tip=v3, mode="teleop"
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
    report = import_bags(c, tmp_path / "o.zarr", inputs=[path])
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
        header=header(ts, False, T0), format="jpeg", data=cv2.imencode(".jpg", smooth[..., 1])[1]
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
        import_bags(cfg(), tmp_path / "o.zarr", inputs=[src])
    import_bags(cfg(size="3x4"), tmp_path / "o.zarr", inputs=[src])
    assert Store(tmp_path / "o.zarr").array("eye_in_hand_image").shape[1:] == (3, 4, 3)
