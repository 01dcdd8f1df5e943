"""Bag import: synthetic bags in every format, checked against a plain resampling rule.

Bags are written here with rosbags' own writers (`bag_helpers`). Synthetic episodes encode what
was written in the values (an image's red channel is its index, joint positions are their
stamp), so every imported frame is checked against a plain re-implementation of the resampling
rule on the written messages: formats, clocks, source folders, digests, WAL, invalid stamps.
"""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
from dataclasses import replace

import numpy as np
import pytest
from rosbags.rosbag2 import Reader as Reader2

from pipeline.errors import SourceError
from pipeline.sources import digest
from pipeline.sources.bags import find_bags, import_bags
from pipeline.sources.bags import frames as frame_sink
from pipeline.store import Store
from tests.sources.bag_helpers import (
    JOINTS,
    NS,
    STATE,
    T0,
    cfg,
    check_against,
    episode,
    image_msg,
    joint_msg,
    pixels,
    raw_sec_nsec,
    reference,
    write_bag,
)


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
    report = import_bags(cfg(tolerance=0.25), out, inputs=[tmp_path / name])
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
        report = import_bags(cfg(clock=clock), out, inputs=[tmp_path / "bare.mcap"])
        frames, _ = reference(ep.truth, 10, 0.5, clock)
        check_against(out, frames)
        assert report.episodes[0].clock == clock
        results[clock] = Store(out).array("state")[:]
    assert not np.array_equal(results["header"][:5], results["log"][:5])


def test_stamps_seconds_behind_log_time_and_lazy_decoding(tmp_path, monkeypatch):
    ep = episode(seconds=3.0, lag=(2.0, 0.0, 0.5))  # the camera's stamps 2 s behind log time
    write_bag(tmp_path / "ep.bag", "ros1", ep.recs)
    decoded = []
    real = frame_sink.decode_image
    monkeypatch.setattr(frame_sink, "decode_image", lambda m, w: decoded.append(1) or real(m, w))
    report = import_bags(cfg(fps=5), tmp_path / "o.zarr", inputs=[tmp_path / "ep.bag"])
    frames, dropped = reference(ep.truth, 5, 0.5, "header")
    check_against(tmp_path / "o.zarr", frames)
    assert report.dropped == dropped and report.episodes[0].warnings == []
    assert len(decoded) == len(frames) < len(ep.truth["image"]) / 2  # 15 Hz camera, 5 fps


def test_gap_fails_when_asked_and_writes_nothing(tmp_path):
    ep = episode(gap=(0.8, 1.4))
    write_bag(tmp_path / "ep.bag", "ros1", ep.recs)
    out = tmp_path / "out.zarr"
    with pytest.raises(SourceError, match=r"/cam/image has no message within 0.25 s.*--on-gap"):
        import_bags(cfg(tolerance=0.25, on_gap="fail"), out, inputs=[tmp_path / "ep.bag"])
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
    report = import_bags(cfg(), out, inputs=[src])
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
    first = import_bags(cfg(), tmp_path / "o.zarr", inputs=[bag]).sha256
    assert (
        first == hashlib.sha256(hashlib.sha256(bag.read_bytes()).hexdigest().encode()).hexdigest()
    )

    def no_child(*args, **kwargs):
        raise AssertionError("hashed again")

    monkeypatch.setattr(digest.subprocess, "Popen", no_child)
    assert import_bags(cfg(fps=5), tmp_path / "o.zarr", inputs=[bag], force=True).sha256 == first
    monkeypatch.undo()
    monkeypatch.setenv("S2_CACHE_DIR", str(tmp_path / "cache"))
    data = bytearray(bag.read_bytes())
    data[-1] ^= 1  # same size; the index's last byte, harmless to the reader
    bag.write_bytes(bytes(data))
    assert import_bags(cfg(), tmp_path / "o.zarr", inputs=[bag], force=True).sha256 != first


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
        report = import_bags(cfg(), tmp_path / "out.zarr", inputs=[ro])
    finally:
        ro.chmod(0o755)
    check_against(tmp_path / "out.zarr", reference(ep.truth, 10, 0.5, "header")[0])
    assert report.frames > 0


def test_bad_header_stamps(tmp_path):
    ep = episode(seconds=1.0)
    zero = pixels(0)  # the first image has a zero stamp: the episode goes on log time

    def first(ts, r):
        return image_msg(ts, r, raw_sec_nsec(ts, r, 0, 0), zero)

    ep.recs[0] = replace(ep.recs[0], build=first)
    write_bag(tmp_path / "a.bag", "ros1", ep.recs)
    with pytest.raises(SourceError, match=r"invalid header stamp 0s 0ns.*--on-bad-stamp log"):
        import_bags(cfg(on_bad_stamp="fail"), tmp_path / "x.zarr", inputs=[tmp_path / "a.bag"])
    report = import_bags(cfg(), tmp_path / "x.zarr", inputs=[tmp_path / "a.bag"])
    assert report.episodes[0].clock == "log"
    assert report.episodes[0].warnings == [
        "/cam/image: invalid header stamp 0s 0ns: aligned on log time"
    ]
    check_against(tmp_path / "x.zarr", reference(ep.truth, 10, 0.5, "log")[0])

    ep = episode(seconds=1.0)  # a later stamp with nanosec >= 1e9: that message uses log time
    k = next(i for i, r in enumerate(ep.recs) if r.topic == STATE and r.log > T0 + NS // 2)

    def bad(ts, r):
        msg = joint_msg(ts, r, 0, JOINTS, np.zeros(7))
        return replace(msg, header=raw_sec_nsec(ts, r, 5, 2 * NS))

    ep.recs[k] = replace(ep.recs[k], build=bad)
    write_bag(tmp_path / "b.bag", "ros1", ep.recs)
    report = import_bags(cfg(), tmp_path / "y.zarr", inputs=[tmp_path / "b.bag"])
    assert report.episodes[0].clock == "header"
    assert report.episodes[0].warnings == [
        "/arm/joint_states: 1 invalid header stamps replaced by log time"
    ]
    with pytest.raises(SourceError, match="invalid header stamp at log time"):
        import_bags(cfg(on_bad_stamp="fail"), tmp_path / "z.zarr", inputs=[tmp_path / "b.bag"])
