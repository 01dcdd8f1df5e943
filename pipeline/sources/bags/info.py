"""`s2 bags info`: what a bag holds, to pick the topics and the clock of an import from.

Per bag, per topic: the message type, count, rate, time span, whether it has header stamps,
how far they lag log time, how many are invalid, and for image topics the encoding and size.
Every message is read once, without deserializing (but for one image per image topic). A bag
whose definitions cannot be used is still listed, with the topics and counts its storage
declares and the reason.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader as Reader2

from pipeline.errors import S2Error, SourceError
from pipeline.sources.bags.clocks import StampFn, stamp_ns, stamp_reader
from pipeline.sources.bags.files import Bag, Stager, find_bags
from pipeline.sources.bags.images import IMAGE_TYPES, decode_image
from pipeline.sources.bags.reading import deserialize, messages, open_bag


def bag_info(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """Per bag: every topic's type, count, rate, time span and stamps, to pick topics from.

    Reads every message once (without deserializing, but for one image per image topic).
    """
    out = []
    with tempfile.TemporaryDirectory(prefix="s2-bags-") as tmp:
        stager = Stager(Path(tmp))
        for bag in find_bags(paths):
            try:
                with open_bag(bag, stager) as reader:
                    out.append(_scan(reader, bag))
            except SourceError as exc:  # show what can be shown without the definitions
                out.append(_raw_info(bag, stager.paths(bag), str(exc)))
    return out


def _scan(reader: AnyReader, bag: Bag) -> dict[str, Any]:
    defs = reader.typestore.fielddefs
    topics: dict[str, dict[str, Any]] = {}
    stamps: dict[tuple[str, str], StampFn | None] = {}
    for topic, info in sorted(reader.topics.items()):
        topics[topic] = {"topic": topic, "type": info.msgtype, "count": 0, "rate_hz": None}
        topics[topic].update(first_s=None, last_s=None, header=False, stamp_lag_s=None)
        topics[topic].update(bad_stamps=0, image=None)
    lag: Counter[str] = Counter()
    start = reader.start_time if reader.message_count else 0
    for conn, now, raw in messages(reader, [], bag):
        t = topics[conn.topic]
        key = (conn.topic, conn.msgtype)
        if key not in stamps:
            stamps[key] = stamp_reader(defs, conn.msgtype, bag.ros2)
        rel = (now - start) / 1e9
        t["count"] += 1
        t["first_s"] = rel if t["first_s"] is None else t["first_s"]
        t["last_s"] = rel
        if fn := stamps[key]:
            t["header"] = True
            stamp = stamp_ns(*fn(raw))
            if stamp is None:
                t["bad_stamps"] += 1
            else:
                lag[conn.topic] += now - stamp
        if t["image"] is None and conn.msgtype in IMAGE_TYPES:
            t["image"] = _describe_image(reader, raw, conn, bag)
    lost = _totals(reader, topics, lag)
    return {
        "name": bag.name,
        "path": str(bag.path),
        "format": bag.format,
        "start_ns": start,
        "duration_s": round(reader.duration / 1e9, 6) if reader.message_count else 0.0,
        "messages": sum(t["count"] for t in topics.values()),
        "topics": list(topics.values()),
        "lost": lost,
        "notes": ([bag.note] if bag.note else [])
        + [
            f"{name}: the index declares {topics[name]['declared']} messages, {n} of them "
            "cannot be read (damaged file)"
            for name, n in lost.items()
        ],
    }


def _totals(
    reader: AnyReader, topics: dict[str, dict[str, Any]], lag: Counter[str]
) -> dict[str, int]:
    """Each topic's declared count, rate and mean stamp lag, from its messages' tallies; and
    per topic the messages the index declares that could not be read."""
    lost = {}
    for name, t in topics.items():
        t["declared"] = reader.topics[name].msgcount
        if t["declared"] > t["count"]:
            lost[name] = t["declared"] - t["count"]
        if t["count"] > 1 and t["last_s"] > t["first_s"]:
            t["rate_hz"] = round((t["count"] - 1) / (t["last_s"] - t["first_s"]), 3)
        good = t["count"] - t["bad_stamps"]
        if t["header"] and good:
            t["stamp_lag_s"] = round(lag[name] / good / 1e9, 6)
    return lost


def _describe_image(reader: AnyReader, raw: bytes, conn: Connection, bag: Bag) -> str:
    try:
        msg = deserialize(reader, raw, conn, bag)
        if hasattr(msg, "format"):
            h, w = decode_image(msg, conn.topic).shape[:2]
            return f"{msg.format} {w}x{h}"
        return f"{msg.encoding} {msg.width}x{msg.height}"
    except S2Error as exc:
        return f"undecodable ({exc})"


def _raw_info(bag: Bag, paths: Sequence[Path], error: str) -> dict[str, Any]:
    """Topics and counts straight from the storage, for a bag whose types cannot be used."""
    topics: dict[str, dict[str, Any]] = {}
    for path in paths:
        with contextlib.suppress(Exception):
            reader = Reader2(path) if bag.ros2 else Reader1(path)
            with reader:
                for c in reader.connections:
                    t = topics.setdefault(
                        c.topic, {"topic": c.topic, "type": c.msgtype, "count": 0}
                    )
                    t["count"] += c.msgcount
    return {
        "name": bag.name,
        "path": str(bag.path),
        "format": bag.format,
        "start_ns": None,
        "duration_s": None,
        "messages": sum(t["count"] for t in topics.values()),
        "topics": sorted(topics.values(), key=lambda t: t["topic"]),
        "notes": [*([bag.note] if bag.note else []), error],
    }
