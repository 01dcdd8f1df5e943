"""Which clock an episode is aligned on, and each message's time on it.

Two clocks: `header` (header.stamp, when the data was captured) and `log` (when the recorder
received the message). Stamps are read from the raw bytes, without deserializing. An episode is
put on log time when a stream has no header or its first message has an invalid stamp (0, or
nanoseconds >= 1e9), with a note, or refused (`on_bad_stamp: fail`). A later invalid stamp on
the header clock is replaced by the message's log time minus its stream's latest delay (log
time - stamp), so it stays on the header clock's scale; the `Clock` of one episode keeps those
delays and counts the stamps it replaced.
"""

from __future__ import annotations

import struct
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection, Nodetype

from pipeline.config import BagSourceConfig
from pipeline.errors import SourceError
from pipeline.sources.bags.files import Bag
from pipeline.sources.bags.reading import HEADER, messages

StampFn = Callable[[bytes], tuple[int, int]]


class Stamped(Protocol):
    """A stream as its clock sees it (`streams.Stream`): stamp readers per message type."""

    @property
    def role(self) -> str: ...

    @property
    def topic(self) -> str: ...

    @property
    def conns(self) -> list[Connection]: ...

    @property
    def stamp(self) -> dict[str, StampFn | None]: ...


def stamp_reader(fielddefs: dict[str, Any], msgtype: str, ros2: bool) -> StampFn | None:
    """Read header.stamp from the raw bytes (no deserialization), or None if there is none.

    A header is a message's first field: ROS1 writes seq, then the stamp; CDR writes a 4-byte
    encapsulation (byte 1: 1 = little endian), then the stamp.
    """
    fields = fielddefs.get(msgtype, ((), []))[1]
    if not fields or tuple(fields[0][1]) != (Nodetype.NAME, HEADER) or HEADER not in fielddefs:
        return None
    names = [f[0] for f in fielddefs[HEADER][1]]
    offset = 4 if ros2 else 0
    if names[:1] == ["seq"]:
        offset, names = offset + 4, names[1:]
    if names[:1] != ["stamp"]:
        return None
    if not ros2:
        ros1 = struct.Struct("<II").unpack_from
        return lambda raw: ros1(raw, offset)
    le, be = struct.Struct("<iI").unpack_from, struct.Struct(">iI").unpack_from
    return lambda raw: (le if raw[1] == 1 else be)(raw, offset)


def stamp_ns(sec: int, nsec: int) -> int | None:
    """Nanoseconds of a header stamp, or None for the invalid ones (0, nsec >= 1e9, < 0)."""
    if sec < 0 or not 0 <= nsec < 1_000_000_000 or (sec == 0 and nsec == 0):
        return None
    return sec * 1_000_000_000 + nsec


@dataclass
class Clock:
    """One episode's clock, from `choose_clock`; `time` puts each message on it."""

    bag: Bag
    header: bool  # header stamps (else log time)
    t0: int  # the first instant every stream has a message, on this clock
    notes: list[str]  # why the episode is on log time, if it is
    on_bad_stamp: str  # a later invalid stamp: "log" time, or "fail"
    bad: Counter[str] = field(default_factory=Counter)  # per topic: invalid stamps replaced
    delay: dict[str, int] = field(default_factory=dict)  # per role: log time - latest stamp

    @property
    def name(self) -> str:
        return "header" if self.header else "log"

    def time(self, s: Stamped, conn: Connection, raw: bytes, now: int) -> int:
        """The time of one message of `s` (read at log time `now`) on this clock."""
        if not self.header:
            return now
        fn = s.stamp[conn.msgtype]
        stamp = stamp_ns(*fn(raw)) if fn else None
        if stamp is None:  # a later invalid stamp: log time, on the header clock's scale
            if self.on_bad_stamp == "fail":
                raise SourceError(
                    f"{self.bag.path}: {s.topic}: invalid header stamp at log time "
                    f"{now / 1e9:.3f}; pass --on-bad-stamp log to use log time"
                )
            self.bad[s.topic] += 1
            return now - self.delay.get(s.role, 0)
        self.delay[s.role] = now - stamp
        return stamp


def choose_clock(
    reader: AnyReader, bag: Bag, streams: Mapping[str, Stamped], cfg: BagSourceConfig
) -> Clock:
    """Header or log clock for this episode, from each stream's first message; and t0."""
    notes: list[str] = []
    firsts: dict[str, tuple[int, int | None]] = {}
    for role, s in streams.items():
        it = messages(reader, s.conns, bag)
        first = next(it, None)
        it.close()
        if first is None:
            raise SourceError(f"{bag.path}: {s.topic} has no messages")
        conn, now, raw = first
        fn = s.stamp[conn.msgtype]
        firsts[role] = (now, stamp_ns(*fn(raw)) if fn else None)
        if cfg.clock == "header" and fn is None:
            notes.append(f"{s.topic} ({conn.msgtype}) has no header: aligned on log time")
        elif cfg.clock == "header" and fn is not None and firsts[role][1] is None:
            sec, nsec = fn(raw)
            if cfg.on_bad_stamp == "fail":
                raise SourceError(
                    f"{bag.path}: {s.topic}: invalid header stamp {sec}s {nsec}ns; pass "
                    "--on-bad-stamp log (on_bad_stamp: log) or --clock log to align on log time"
                )
            notes.append(f"{s.topic}: invalid header stamp {sec}s {nsec}ns: aligned on log time")
    notes = list(dict.fromkeys(notes))  # a topic in two roles is reported once
    header = cfg.clock == "header" and not notes
    t0 = max(h if header and h is not None else now for now, h in firsts.values())
    return Clock(bag, header, t0, notes, cfg.on_bad_stamp)
