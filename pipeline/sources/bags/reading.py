"""Opening ROS1 / ROS2 bags with rosbags and reading their messages, refusing damaged ones.

ROS2 bags are read from their storage files, not through metadata.yaml: rosbags matches the
metadata's topics to the database's by QoS profile and silently yields no messages when the two
disagree (the rosbag2 talker test bag does), and bare files have no metadata anyway. Everything
rosbags raises on a damaged bag (truncated chunks, index and data that disagree, definitions that
refer to undefined types, messages that do not decompress) becomes one `SourceError` here that
names the bag and, where there is one, the tool that repairs it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Generator, Iterator, Sequence
from pathlib import Path
from typing import Any

from backports import zstd
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection, MessageDefinitionFormat, Nodetype
from rosbags.rosbag2 import Reader as Reader2
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from pipeline.errors import SourceError, os_error_message
from pipeline.sources.bags.files import Bag, Stager

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"  # CDR payloads start with 0x00: never mistaken for zstd
HEADER = "std_msgs/msg/Header"  # a message's first field when it has a header


_ROS2_STORE: Typestore | None = None


def ros2_store() -> Typestore:
    """Standard ROS 2 types, for bags recorded without message definitions (before Iron)."""
    global _ROS2_STORE
    if _ROS2_STORE is None:
        _ROS2_STORE = get_typestore(Stores.ROS2_HUMBLE)
    return _ROS2_STORE


@contextlib.contextmanager
def open_bag(bag: Bag, stager: Stager) -> Iterator[AnyReader]:
    for path in bag.storage:
        try:
            with path.open("rb") as f:
                f.read(1)
        except OSError as exc:
            raise SourceError(f"cannot read the bag: {os_error_message(exc, path)}") from None
    paths = stager.paths(bag)
    try:
        reader = AnyReader(paths, default_typestore=ros2_store() if bag.ros2 else None)
        reader.open()
    except Exception as exc:  # rosbags raises many types for damaged or unusual bags
        raise SourceError(_cannot_read(bag, paths, exc)) from exc
    try:
        yield reader
    finally:
        reader.close()


def first_line(exc: BaseException) -> str:
    text = str(exc) if isinstance(exc, UnicodeError) else " ".join(str(a) for a in exc.args)
    lines = text.strip().splitlines()
    return (lines or [type(exc).__name__])[0][:200]


# What rosbags says when a recording stopped early: the repair tools rebuild what is missing.
_TRUNCATED = ("index", "header could not be read", "magic", "summary", "footer", "truncat", "eof")


def _cannot_read(bag: Bag, paths: Sequence[Path], exc: BaseException) -> str:
    why = first_line(exc)
    if why.startswith("Could not parse"):
        if idl := _idl_types(paths):
            return (
                f"{bag.path}: the message definition of {', '.join(idl)} is ROS 2 IDL that "
                "rosbags cannot parse; re-record with .msg definitions (ros2msg) or convert "
                "the bag"
            )
        return (
            f"{bag.path}: a message definition in the bag cannot be parsed ({why}); the bag "
            "is damaged"
        )
    if bag.ros2 and not any(p.suffix == ".mcap" for p in paths):
        hint = "the database looks damaged or truncated"
    elif not any(word in why.lower() for word in _TRUNCATED):
        hint = "the file is damaged"
    elif bag.ros2:
        hint = "if the recording was interrupted, `mcap recover` can repair the file"
    else:
        hint = "if the recording was interrupted, `rosbag reindex` on a copy can repair it"
    return f"{bag.path}: cannot read this bag ({why}); {hint}"


def _idl_types(paths: Sequence[Path]) -> list[str]:
    """Message types whose definitions are IDL, found without parsing any definition."""
    found: set[str] = set()
    for path in paths:
        with contextlib.suppress(Exception), Reader2(path) as reader:
            found |= {
                c.msgtype
                for c in reader.connections
                if c.msgdef.format == MessageDefinitionFormat.IDL
            }
    return sorted(found)


def messages(
    reader: AnyReader, conns: Sequence[Connection], bag: Bag
) -> Generator[tuple[Connection, int, bytes], None, None]:
    """rosbags' message stream with its read errors turned into one clear SourceError.

    Every storage yields messages in log-time order (sqlite by its timestamp index, ROS1 and
    mcap by merging their chunks), so a log time that goes back means the file contradicts
    itself (an index and a table that disagree): the bag is damaged, and refused."""
    it = reader.messages(connections=conns)
    last = -(2**63)
    try:
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except Exception as exc:  # truncated chunks, damaged databases, bad compression
                raise SourceError(
                    f"{bag.path}: cannot read past some point ({first_line(exc)}); the file "
                    "is damaged or truncated"
                ) from exc
            if t < last:
                raise SourceError(
                    f"{bag.path}: a message on {conn.topic} is stored with log time "
                    f"{t / 1e9:.3f} s after one at {last / 1e9:.3f} s; the file's index and its "
                    "data disagree: the file is damaged"
                )
            last = t
            if bag.ros2 and raw[:4] == ZSTD_MAGIC:  # rosbag2 'message' compression
                try:
                    raw = zstd.decompress(raw)
                except (zstd.ZstdError, ValueError, MemoryError) as exc:
                    raise SourceError(
                        f"{bag.path}: a message on {conn.topic} at log time {t / 1e9:.3f} s does "
                        f"not decompress ({first_line(exc)}); the bag is damaged"
                    ) from exc
            yield conn, t, raw
    finally:
        it.close()


def deserialize(reader: AnyReader, raw: bytes, conn: Connection, bag: Bag) -> Any:
    try:
        return reader.deserialize(raw, conn.msgtype)
    except Exception as exc:
        raise SourceError(
            f"{bag.path}: cannot deserialize a {conn.msgtype} message on {conn.topic} "
            f"({first_line(exc)})"
        ) from exc


IMAGE_FIELDS = {
    "sensor_msgs/msg/Image": {"height", "width", "encoding", "is_bigendian", "step", "data"},
    "sensor_msgs/msg/CompressedImage": {"format", "data"},
}


def ensure_type(reader: AnyReader, bag: Bag, conn: Connection) -> None:
    """Make `conn`'s type deserializable; standard ROS 2 types fill in missing definitions.
    A definition the bag carries must be whole: every type it refers to defined, and an image
    type with the fields an image has (a damaged definition is refused here, not half-way)."""
    have = reader.typestore.fielddefs
    if conn.msgtype in have:
        _check_definition(have, conn, bag)
        return
    std = ros2_store().fielddefs
    if bag.ros2 and conn.msgtype in std:
        needed, todo = set(), [conn.msgtype]
        while todo:
            name = todo.pop()
            if name in needed or name in have:
                continue
            needed.add(name)
            todo += [n for _, desc in std[name][1] if (n := name_of(desc))]
        reader.typestore.register({n: std[n] for n in needed})
        return
    raise SourceError(
        f"{bag.path}: topic {conn.topic} has type {conn.msgtype}, whose definition is neither "
        "in the bag nor a standard ROS 2 type; record with a rosbag2 that stores definitions "
        "(Iron or later) or pick another topic"
    )


def _check_definition(defs: dict[str, Any], conn: Connection, bag: Bag) -> None:
    seen, todo = set(), [conn.msgtype]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in defs:
            raise SourceError(
                f"{bag.path}: the definition of {conn.msgtype} (topic {conn.topic}) refers to "
                f"{name}, which the bag does not define; its message definitions are damaged"
            )
        todo += [n for _, desc in defs[name][1] if (n := name_of(desc))]
    if missing := IMAGE_FIELDS.get(conn.msgtype, set()) - {f for f, _ in defs[conn.msgtype][1]}:
        raise SourceError(
            f"{bag.path}: the bag's definition of {conn.msgtype} (topic {conn.topic}) lacks "
            f"{', '.join(sorted(missing))}; its message definitions are damaged"
        )


def name_of(desc: Any) -> str | None:
    """The message type a field refers to (directly or as array / sequence), if any."""
    kind, detail = desc
    if kind == Nodetype.NAME:
        return str(detail)
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return name_of(detail[0])
    return None
