"""Bag import of real third-party bags (../shared/realdata, see PROVENANCE.md)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader as Reader2

from pipeline import cli
from pipeline.errors import SourceError
from pipeline.sources.bags import bag_info, import_bags
from pipeline.sources.bags.fields import Vector
from pipeline.store import Store
from tests.conftest import REALDATA, needs_realdata
from tests.sources.bag_helpers import cfg, fails


def _real(*parts: str) -> Path:
    return REALDATA.joinpath(*parts)


@needs_realdata
@pytest.mark.slow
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
        report = import_bags(c, out, inputs=[bag])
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
    report = import_bags(c, tmp_path / "o.zarr", inputs=[bag])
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
    report = import_bags(c, tmp_path / "a.zarr", inputs=[bag])
    assert report.frames == 1 and report.episodes[0].clock == "log"
    assert any("invalid header stamp 0s 0ns" in w for w in report.episodes[0].warnings)
    img = Store(tmp_path / "a.zarr").array("eye_in_hand_image")[0]
    np.testing.assert_array_equal(img, np.asarray(msgs["/image"].data).reshape(240, 360, 3))
    c = cfg(image_topic="/compressedimage", state_topic=None, action_topic="/point", tolerance=1)
    import_bags(c, tmp_path / "b.zarr", inputs=[bag])
    png = cv2.imdecode(np.asarray(msgs["/compressedimage"].data), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(
        Store(tmp_path / "b.zarr").array("eye_in_hand_image")[0], png[..., ::-1]
    )
    p = msgs["/point"]
    np.testing.assert_array_equal(
        Store(tmp_path / "b.zarr").array("action")[0], np.float32([p.x, p.y, p.z])
    )
    with pytest.raises(SourceError, match="invalid header stamp"):
        import_bags(replace(c, on_bad_stamp="fail"), tmp_path / "c.zarr", inputs=[bag])


@needs_realdata
def test_real_kuka_joint_states_and_compressed_chunks(tmp_path):
    kuka = bag_info([_real("ros1", "kuka_lwr_joint_states.bag")])[0]
    js = kuka["topics"][0]
    assert (js["topic"], js["count"]) == ("/joint_states", 4101)
    assert 99 < js["rate_hz"] < 101 and 40 < kuka["duration_s"] < 42 and js["stamp_lag_s"] < 0.01
    with AnyReader([_real("ros1", "kuka_lwr_joint_states.bag")]) as r:
        vec = Vector("state", "position+velocity", None)
        conn = r.connections[0]
        leaves = vec.plan(r.typestore.fielddefs, conn.msgtype, "kuka")
        raw = next(r.messages())[2]
        values = vec.extract(r.deserialize(raw, conn.msgtype), leaves, "kuka")
    assert values is not None and len(values) == 14 and vec.joints[0] == "lwr_arm_0_joint"
    fails(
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
@pytest.mark.slow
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
            vec = Vector("state", "int32_value+float64_value", None)
            leaves = vec.plan(r.typestore.fielddefs, conn.msgtype, "cdr")
            msg = r.deserialize(next(r.messages([conn]))[2], conn.msgtype)
            np.testing.assert_array_equal(vec.extract(msg, leaves, "cdr"), [123, 0.0])
    talker = _real("ros2_sqlite3", "rosbag2_talker")
    info = {t["topic"]: t["count"] for t in bag_info([talker])[0]["topics"]}
    assert info == {"/parameter_events": 0, "/rosout": 10, "/topic": 10}
    with Reader2(talker) as plain:  # through metadata.yaml, QoS mismatch: nothing at all
        assert sum(1 for _ in plain.messages()) == 0
    fails(
        [talker],
        tmp_path / "t.zarr",
        cfg(image_topic="/parameter_events"),
        "/parameter_events has no messages",
    )
    fails(
        [talker],
        tmp_path / "t.zarr",
        cfg(image_topic="/topic", state_topic=None, action_topic="/rosout"),
        "carries std_msgs/msg/String",
    )
    bare = _real("ros2_sqlite3", "fiducials_aruco_transforms_bare")
    assert bag_info([bare])[0]["topics"][0]["count"] == 1
    fails(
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
    fails(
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
    fails(
        [ros1_custom],
        tmp_path / "e.zarr",
        c,
        "carries event_camera_msgs/msg/EventPacket, not sensor_msgs/Image",
    )
    c = cfg(image_topic="/x", state_topic="/event_camera/events", state_field="width+height")
    fails([ros1_custom], tmp_path / "e.zarr", c, "no topic '/x'")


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
    report = import_bags(c, tmp_path / "o.zarr", inputs=[bag])
    assert report.frames == 3 and report.episodes[0].clock == "log"
    img = Store(tmp_path / "o.zarr").array("eye_in_hand_image")[:]
    assert (img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all()
    np.testing.assert_array_equal(Store(tmp_path / "o.zarr").array("action")[:], [[2, 2]] * 3)
    fails([bag], tmp_path / "x.zarr", replace(c, on_bad_stamp="fail"), "invalid header stamp")
