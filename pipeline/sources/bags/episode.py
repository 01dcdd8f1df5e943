"""One bag read into one episode: messages on the episode's clock, resampled into frames.

The image, action and optional state streams are read one message at a time (in log-time
order) and resampled onto a fixed-rate grid that starts when every stream has a message: at
each grid time a stream contributes its latest message at or before that time (no look-ahead),
and a stream whose latest message is older than the tolerance makes a gap (the frame is
dropped, or the import fails). What could not be used is counted and reported per topic:
messages the index declares but that cannot be read, invalid stamps, vectors lacking a joint,
messages out of order or late on the aligned clock.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection
from tqdm import tqdm

from pipeline.config import BagSourceConfig
from pipeline.errors import SourceError
from pipeline.sources.bags.clocks import Clock, choose_clock
from pipeline.sources.bags.fields import Vector, check_dim
from pipeline.sources.bags.files import Bag
from pipeline.sources.bags.frames import FrameSink
from pipeline.sources.bags.reading import deserialize, messages
from pipeline.sources.bags.resample import Aligner, GapError
from pipeline.sources.bags.streams import Stream

MAX_SLACK_NS = 2_000_000_000  # how long a stalled stream may hold the grid back


@dataclass
class EpisodeReport:
    """What one bag became."""

    name: str
    path: str
    frames: int
    dropped: int
    clock: str  # the clock this episode was aligned on
    start_ns: int  # first grid time on that clock
    warnings: list[str] = field(default_factory=list)
    sha256: str = ""  # combined_sha256 of the bag's files
    lost: dict[str, int] = field(default_factory=dict)  # per topic: declared, but unreadable
    nonfinite: dict[str, int] = field(default_factory=dict)  # per array: NaN / inf kept


@dataclass(frozen=True)
class Episodes:
    """What the episodes of one import share: the config, the vectors' layouts (one across
    all bags), the store's frame sink and the progress bar."""

    cfg: BagSourceConfig
    vectors: dict[str, Vector]
    sink: FrameSink
    bar: tqdm

    def read(self, reader: AnyReader, bag: Bag, streams: dict[str, Stream]) -> EpisodeReport:
        """Append `bag`'s frames to the store's current episode; what it became."""
        clock = choose_clock(reader, bag, streams, self.cfg)
        self.sink.begin(reader, bag, sum(c.msgcount for c in streams["image"].conns), clock.t0)
        episode = _Episode(self, reader, bag, streams, clock)
        self.bar.set_postfix_str(bag.name)
        episode.run()
        return episode.report()


class _Episode:
    """One bag being read: its counters, kept from its first message to its report."""

    def __init__(
        self,
        shared: Episodes,
        reader: AnyReader,
        bag: Bag,
        streams: dict[str, Stream],
        clock: Clock,
    ) -> None:
        self.shared = shared
        self.reader = reader
        self.bag = bag
        self.streams = streams
        self.clock = clock
        cfg = shared.cfg
        tol = round(cfg.tolerance * 1e9)
        self.aligner = Aligner(
            list(streams),
            clock.t0,
            period=round(1e9 / cfg.fps),
            tolerance=tol,
            # How long a stalled stream holds frames back: bounded, so that memory is too.
            slack=min(tol, MAX_SLACK_NS) if clock.header else 0,
            fail_on_gap=cfg.on_gap == "fail",
        )
        self.read: Counter[int] = Counter()  # messages read per connection, vs. those declared
        self.skipped: Counter[str] = Counter()  # per topic: vectors lacking a joint
        self.by_topic: dict[str, list[Stream]] = {}
        self.conns: dict[int, Connection] = {}
        for s in streams.values():
            self.by_topic.setdefault(s.topic, []).append(s)
            self.conns.update({id(c): c for c in s.conns})

    def run(self) -> None:
        """Every message in, every frame out; a gap (on_gap: fail) is a SourceError."""
        sink = self.shared.sink
        try:
            for conn, now, raw in messages(self.reader, list(self.conns.values()), self.bag):
                self.read[id(conn)] += 1
                self._message(conn, now, raw)
            for g, values in self.aligner.finish():
                sink.frame(g, values)
        except GapError as gap:
            s = self.streams[gap.role]
            raise SourceError(
                f"{self.bag.path}: {s.topic} has no message within {self.shared.cfg.tolerance:g} "
                f"s of grid time {(gap.t - self.clock.t0) / 1e9:.3f} s (its latest is "
                f"{gap.age / 1e9:.3f} s old); raise --tolerance, or pass --on-gap drop to drop "
                "such frames"
            ) from None

    def _message(self, conn: Connection, now: int, raw: bytes) -> None:
        """One message, to each stream of its topic (a topic may serve two roles)."""
        msg = None
        for s in self.by_topic[conn.topic]:
            t = self.clock.time(s, conn, raw, now)
            value: Any = (raw, conn)  # images: decoded only if a frame uses them
            if s.leaves is not None:
                msg = msg if msg is not None else deserialize(self.reader, raw, conn, self.bag)
                vector = self.shared.vectors[s.role]
                where = f"{self.bag.path}: {s.topic}"
                value = vector.extract(msg, s.leaves[conn.msgtype], where)
                if value is None:
                    self.skipped[s.topic] += 1
                    continue
                check_dim(vector, value, where)
            k = self.aligner.k
            for g, values in self.aligner.push(s.role, t, now, value):
                self.shared.sink.frame(g, values)
            self.shared.bar.update(self.aligner.k - k)

    def report(self) -> EpisodeReport:
        lost = _lost(self.bag, list(self.conns.values()), self.read, self.shared.cfg)
        aligner, streams = self.aligner, self.streams
        if aligner.frames == 0:
            raise SourceError(_why_empty(self.bag, streams, aligner, self.clock.t0))
        notes = list(self.clock.notes)
        for topic, n in lost.items():
            notes.append(f"{topic}: {n} messages declared in the bag's index could not be read")
        for topic, n in self.clock.bad.items():
            notes.append(f"{topic}: {n} invalid header stamps replaced by log time")
        for topic, n in self.skipped.items():
            notes.append(f"{topic}: {n} messages without every joint (or value) skipped")
        for label, counter in (("out of order", aligner.backwards), ("late", aligner.late)):
            for role, n in counter.items():
                notes.append(f"{streams[role].topic}: {n} messages {label} on the aligned clock")
        return EpisodeReport(
            name=self.bag.name,
            path=str(self.bag.path),
            frames=aligner.frames,
            dropped=aligner.dropped,
            clock=self.clock.name,
            start_ns=self.clock.t0,
            warnings=notes,
            lost=lost,
            nonfinite=self.shared.sink.finite.report(),
        )


def _lost(
    bag: Bag, conns: list[Connection], read: Counter[int], cfg: BagSourceConfig
) -> dict[str, int]:
    """Messages the bag's index (mcap summary, ROS1 chunk index, sqlite table) declares on
    these connections but that could not be read; refused unless on_lost_messages: import."""
    lost: Counter[str] = Counter()
    for conn in conns:
        if conn.msgcount > read[id(conn)]:
            lost[conn.topic] += conn.msgcount - read[id(conn)]
    if lost and cfg.on_lost_messages == "fail":
        topic, n = next(iter(lost.items()))
        declared = sum(c.msgcount for c in conns if c.topic == topic)
        raise SourceError(
            f"{bag.path}: its index declares {declared} messages on {topic} but only "
            f"{declared - n} can be read: the file is damaged (try `mcap recover` or "
            "`rosbag reindex` on a copy); pass --on-lost-messages import "
            "(on_lost_messages: import) to import what can be read"
        )
    return dict(lost)


def _why_empty(bag: Bag, streams: dict[str, Stream], aligner: Aligner, t0: int) -> str:
    missing = [streams[r].topic for r in aligner.roles if r not in aligner.seen]
    if missing:
        return f"{bag.path}: no usable messages on {', '.join(missing)}"
    first = min(aligner.seen, key=lambda r: aligner.seen[r])
    if aligner.seen[first] < t0 - aligner.tol:
        return (
            f"{bag.path}: the streams never overlap: {streams[first].topic} ends "
            f"{(t0 - aligner.seen[first]) / 1e9:.3f} s before every stream has started"
        )
    gap = aligner.any_gap
    stale = f" (first: {streams[gap.role].topic}, {gap.age / 1e9:.3f} s old)" if gap else ""
    return f"{bag.path}: every frame has a stale stream{stale}; raise --tolerance"
