"""Bag import: bad input fails with a clear error and writes nothing."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_typestore

from pipeline.errors import StoreError
from pipeline.sources.bags import import_bags
from tests.sources.bag_helpers import (
    ACTION,
    IMAGE,
    NS,
    Rec,
    cfg,
    episode,
    fails,
    image_msg,
    pixels,
    twist_msg,
    write_bag,
)


def test_bad_input_fails_clearly_and_writes_nothing(tmp_path):
    ep = episode(seconds=1.0)
    good = write_bag(tmp_path / "good.bag", "ros1", ep.recs)
    out = tmp_path / "out.zarr"
    fails(
        [good],
        out,
        cfg(image_topic="/nope"),
        r"no topic '/nope' \(image_topic\); its topics: "
        r"/arm/cmd \(geometry_msgs/msg/TwistStamped\)",
    )
    fails([good], out, cfg(action_topic=None), "no action topic.*--action-topic")
    fails(
        [good],
        out,
        cfg(image_topic=ACTION),
        "carries geometry_msgs/msg/TwistStamped, not sensor_msgs/Image",
    )
    fails([good], out, cfg(size="big"), "expected HxW")
    fails([good], out, cfg(fps=0), "fps is 0.0; it must be between 0.001 and 10000.0")
    fails([tmp_path / "missing.bag"], out, cfg(), "missing.bag: not found")
    (tmp_path / "notes.txt").write_text("x")
    fails([tmp_path / "notes.txt"], out, cfg(), "not a bag")
    empty = tmp_path / "empty"
    empty.mkdir()
    fails([empty], out, cfg(), "no bags in this folder")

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
    fails([good, bad], out, cfg(), "unsupported image encoding '32FC1'")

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
    fails([apart], out, cfg(), "the streams never overlap: /cam/image ends")

    with Writer1(tmp_path / "nomsg.bag") as w:  # topics declared, nothing recorded
        for topic, msgtype in [
            (IMAGE, "sensor_msgs/msg/Image"),
            (ACTION, "geometry_msgs/msg/TwistStamped"),
        ]:
            w.add_connection(topic, msgtype, typestore=get_typestore(Stores.ROS1_NOETIC))
    fails([tmp_path / "nomsg.bag"], out, cfg(state_topic=None), "/cam/image has no messages")

    nometa = tmp_path / "src" / "nometa"
    write_bag(nometa, "sqlite3", ep.recs)
    (nometa / "metadata.yaml").unlink()  # inside a source folder: read the .db3 directly
    report = import_bags(cfg(), out, inputs=[tmp_path / "src"])
    assert report.episodes[0].warnings[0] == "no metadata.yaml: read the storage files"
    with pytest.raises(StoreError, match="already exists"):
        import_bags(cfg(), out, inputs=[tmp_path / "src"])


@pytest.mark.parametrize(
    ("fmt", "hint"), [("ros1", "rosbag reindex"), ("sqlite3", "damaged"), ("mcap", "mcap recover")]
)
def test_truncated_bags(tmp_path, fmt, hint):
    ep = episode(seconds=1.0)
    path = write_bag(tmp_path / ("t.bag" if fmt == "ros1" else "t"), fmt, ep.recs)
    f = path if fmt == "ros1" else next(p for p in path.iterdir() if p.name != "metadata.yaml")
    data = f.read_bytes()
    f.write_bytes(data[: len(data) * 2 // 3])
    fails(
        [path], tmp_path / "o.zarr", cfg(), f"t.*(cannot read|damaged).*{hint}|damaged or truncated"
    )
