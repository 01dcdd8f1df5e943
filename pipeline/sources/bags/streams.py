"""The streams of one bag: which connections feed the image, state and action roles.

Each role's topic is found (with or without its leading slash), its types made deserializable
and checked (an image topic must carry images), and its vector fields planned; no message is
read, so a wrong topic, type or field is refused before any import work.
"""

from __future__ import annotations

from dataclasses import dataclass

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection

from pipeline.config import BagSourceConfig
from pipeline.errors import SourceError
from pipeline.sources.bags.clocks import StampFn, stamp_reader
from pipeline.sources.bags.fields import Leaf, Vector
from pipeline.sources.bags.files import Bag
from pipeline.sources.bags.images import IMAGE_TYPES
from pipeline.sources.bags.reading import ensure_type

OPTION = {"image": "image_topic", "state": "state_topic", "action": "action_topic"}


@dataclass
class Stream:
    """One role's topic and its connections, with stamp readers and field plans per type."""

    role: str
    topic: str
    conns: list[Connection]
    stamp: dict[str, StampFn | None]  # per message type
    leaves: dict[str, list[Leaf]] | None  # per message type; None for the image


def topics(cfg: BagSourceConfig) -> dict[str, str]:
    pairs = {"image": cfg.image_topic, "state": cfg.state_topic, "action": cfg.action_topic}
    return {role: topic for role, topic in pairs.items() if topic}


def resolve_streams(
    reader: AnyReader, bag: Bag, cfg: BagSourceConfig, vectors: dict[str, Vector]
) -> dict[str, Stream]:
    """Resolve each role's topic, then check types and fields; reads no message."""
    found = {role: _topic_conns(reader, bag, role, topic) for role, topic in topics(cfg).items()}
    streams = {}
    for role, conns in found.items():
        where = f"{bag.path}: {conns[0].topic}"
        for conn in conns:
            ensure_type(reader, bag, conn)
            if role == "image" and conn.msgtype not in IMAGE_TYPES:
                raise SourceError(
                    f"{where}: carries {conn.msgtype}, not sensor_msgs/Image or CompressedImage; "
                    "choose an image topic for image_topic (--image-topic)"
                )
        defs = reader.typestore.fielddefs
        types = sorted({c.msgtype for c in conns})
        leaves = None
        if role != "image":
            leaves = {t: vectors[role].plan(defs, t, f"{where} ({role})") for t in types}
        stamp = {t: stamp_reader(defs, t, bag.ros2) for t in types}
        streams[role] = Stream(role, conns[0].topic, conns, stamp, leaves)
    return streams


def _topic_conns(reader: AnyReader, bag: Bag, role: str, topic: str) -> list[Connection]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:  # 'camera/image' and '/camera/image' name the same topic
        alt = topic[1:] if topic.startswith("/") else f"/{topic}"
        conns = [c for c in reader.connections if c.topic == alt]
    if not conns:
        listing = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(reader.topics.items()))
        raise SourceError(
            f"{bag.path}: no topic {topic!r} ({OPTION[role]}); its topics: {listing or 'none'}"
        )
    if sum(c.msgcount for c in conns) == 0:
        raise SourceError(f"{bag.path}: {conns[0].topic} has no messages in this bag")
    return conns
