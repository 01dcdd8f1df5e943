"""ROS1 / ROS2 bags in, an imported store out; with samples/bags.py, the only rosbags importer.

One bag is one episode: a ROS1 `.bag` file, a ROS2 bag folder (sqlite3 or mcap storage, zstd
file or message compression) or a bare `.db3` / `.mcap` file. An image topic, an action topic and
optionally a state topic are read one message at a time and resampled onto a fixed-rate grid that
starts when every stream has a message: at each grid time a stream contributes its latest message
at or before that time (no look-ahead), and a stream whose latest message is older than the
tolerance makes a gap (the frame is dropped, or the import fails). Images are decoded only for the
frames that use them, so memory follows the output frame size, not the bag.

ROS2 bags are read from their storage files, not through metadata.yaml: rosbags matches the
metadata's topics to the database's by QoS profile and silently yields no messages when the two
disagree (the rosbag2 talker test bag does), and bare files have no metadata anyway.

What needs no rosbags lives beside this module: finding bags and staging their files in
bag_files, the fixed-rate grid in resample, the files' hashing and its cache in digest.
"""

from __future__ import annotations

import contextlib
import logging
import re
import struct
import tempfile
from collections import Counter
from collections.abc import Callable, Generator, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from operator import attrgetter
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from backports import zstd
from rosbags.highlevel import AnyReader
from rosbags.image import ImageError, compressed_image_to_cvimage, message_to_cvimage
from rosbags.image.image import to_cvtype
from rosbags.interfaces import Connection, MessageDefinitionFormat, Nodetype
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader as Reader2
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.base import normalize_fieldname
from rosbags.typesys.store import Typestore
from tqdm import tqdm

from pipeline import schema
from pipeline.config import BagSourceConfig, parse_section
from pipeline.errors import ConfigError, S2Error, SourceError, os_error_message
from pipeline.sources.bag_files import Bag, Stager, find_bags
from pipeline.sources.digest import BackgroundDigests, combined_sha256
from pipeline.sources.nonfinite import NonFinite
from pipeline.sources.resample import Aligner, GapError
from pipeline.store import StoreWriter
from pipeline.store.outputs import check_output

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_FIELDS = ("position", "velocity", "effort")
# What a vector is made of when no field is given; other types: every numeric field.
DEFAULT_FIELDS = {
    JOINT_STATE: "position",
    "geometry_msgs/msg/TwistStamped": "linear+angular",
    "geometry_msgs/msg/Twist": "linear+angular",
    "geometry_msgs/msg/PoseStamped": "position+orientation",
    "geometry_msgs/msg/Pose": "position+orientation",
    "std_msgs/msg/Float64MultiArray": "data",
    "std_msgs/msg/Float32MultiArray": "data",
}
NUMERIC = frozenset(
    ["bool", "byte", "char", "float32", "float64"]
    + [f"{s}int{n}" for s in ("", "u") for n in (8, 16, 32, 64)]
)
HEADER = "std_msgs/msg/Header"
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"  # CDR payloads start with 0x00: never mistaken for zstd
OPTION = {"image": "image_topic", "state": "state_topic", "action": "action_topic"}
MAX_SLACK_NS = 2_000_000_000  # how long a stalled stream may hold the grid back
MAX_FRAMES_PER_IMAGE = 50  # upsampling beyond this is a mistake (or a far-off stamp)
MIN_FRAME_LIMIT = 1000
MAX_SIDE = 8192  # pixels: --size beyond 8K a side is a typo, not a camera


# ---------------------------------------------------------------------------------------------
# Opening bags


_ROS2_STORE: Typestore | None = None


def _ros2_store() -> Typestore:
    """Standard ROS 2 types, for bags recorded without message definitions (before Iron)."""
    global _ROS2_STORE
    if _ROS2_STORE is None:
        _ROS2_STORE = get_typestore(Stores.ROS2_HUMBLE)
    return _ROS2_STORE


@contextlib.contextmanager
def _open(bag: Bag, stager: Stager) -> Iterator[AnyReader]:
    for path in bag.storage:
        try:
            with path.open("rb") as f:
                f.read(1)
        except OSError as exc:
            raise SourceError(f"cannot read the bag: {os_error_message(exc, path)}") from None
    paths = stager.paths(bag)
    try:
        reader = AnyReader(paths, default_typestore=_ros2_store() if bag.ros2 else None)
        reader.open()
    except Exception as exc:  # rosbags raises many types for damaged or unusual bags
        raise SourceError(_cannot_read(bag, paths, exc)) from exc
    try:
        yield reader
    finally:
        reader.close()


def _first_line(exc: BaseException) -> str:
    text = str(exc) if isinstance(exc, UnicodeError) else " ".join(str(a) for a in exc.args)
    lines = text.strip().splitlines()
    return (lines or [type(exc).__name__])[0][:200]


# What rosbags says when a recording stopped early: the repair tools rebuild what is missing.
_TRUNCATED = ("index", "header could not be read", "magic", "summary", "footer", "truncat", "eof")


def _cannot_read(bag: Bag, paths: Sequence[Path], exc: BaseException) -> str:
    why = _first_line(exc)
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


def _messages(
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
                    f"{bag.path}: cannot read past some point ({_first_line(exc)}); the file "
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
                        f"not decompress ({_first_line(exc)}); the bag is damaged"
                    ) from exc
            yield conn, t, raw
    finally:
        it.close()


def _deserialize(reader: AnyReader, raw: bytes, conn: Connection, bag: Bag) -> Any:
    try:
        return reader.deserialize(raw, conn.msgtype)
    except Exception as exc:
        raise SourceError(
            f"{bag.path}: cannot deserialize a {conn.msgtype} message on {conn.topic} "
            f"({_first_line(exc)})"
        ) from exc


IMAGE_FIELDS = {
    "sensor_msgs/msg/Image": {"height", "width", "encoding", "is_bigendian", "step", "data"},
    "sensor_msgs/msg/CompressedImage": {"format", "data"},
}


def _ensure_type(reader: AnyReader, bag: Bag, conn: Connection) -> None:
    """Make `conn`'s type deserializable; standard ROS 2 types fill in missing definitions.
    A definition the bag carries must be whole: every type it refers to defined, and an image
    type with the fields an image has (a damaged definition is refused here, not half-way)."""
    have = reader.typestore.fielddefs
    if conn.msgtype in have:
        _check_definition(have, conn, bag)
        return
    std = _ros2_store().fielddefs
    if bag.ros2 and conn.msgtype in std:
        needed, todo = set(), [conn.msgtype]
        while todo:
            name = todo.pop()
            if name in needed or name in have:
                continue
            needed.add(name)
            todo += [n for _, desc in std[name][1] if (n := _name_of(desc))]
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
        todo += [n for _, desc in defs[name][1] if (n := _name_of(desc))]
    if missing := IMAGE_FIELDS.get(conn.msgtype, set()) - {f for f, _ in defs[conn.msgtype][1]}:
        raise SourceError(
            f"{bag.path}: the bag's definition of {conn.msgtype} (topic {conn.topic}) lacks "
            f"{', '.join(sorted(missing))}; its message definitions are damaged"
        )


def _name_of(desc: Any) -> str | None:
    """The message type a field refers to (directly or as array / sequence), if any."""
    kind, detail = desc
    if kind == Nodetype.NAME:
        return str(detail)
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return _name_of(detail[0])
    return None


# ---------------------------------------------------------------------------------------------
# Stamps, images and vectors

StampFn = Callable[[bytes], tuple[int, int]]


def _stamp_reader(fielddefs: dict[str, Any], msgtype: str, ros2: bool) -> StampFn | None:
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


def _stamp_ns(sec: int, nsec: int) -> int | None:
    """Nanoseconds of a header stamp, or None for the invalid ones (0, nsec >= 1e9, < 0)."""
    if sec < 0 or not 0 <= nsec < 1_000_000_000 or (sec == 0 and nsec == 0):
        return None
    return sec * 1_000_000_000 + nsec


def parse_size(size: str | None) -> tuple[int, int] | None:
    """'HxW' -> (H, W)."""
    if size is None:
        return None
    m = re.fullmatch(r"\s*(\d{1,6})\s*[xX]\s*(\d{1,6})\s*", size)
    if not m or 0 in (h := int(m[1]), w := int(m[2])):
        raise ConfigError(f"size {size[:40]!r}: expected HxW in pixels, e.g. 240x320")
    if max(h, w) > MAX_SIDE:
        raise ConfigError(f"size {size!r}: at most {MAX_SIDE} pixels a side")
    return h, w


def decode_image(msg: Any, where: str) -> np.ndarray:
    """An Image or CompressedImage message as (H, W, 3) uint8 RGB."""
    if hasattr(msg, "format"):
        fmt = str(msg.format)
        if "compresseddepth" in fmt.lower().replace(" ", ""):
            raise SourceError(f"{where}: compressedDepth images are not supported")
        try:
            img = compressed_image_to_cvimage(msg)  # BGR(A) or grey, as encoded
        except (AssertionError, cv2.error) as exc:
            raise SourceError(
                f"{where}: cannot decode a CompressedImage of format {fmt!r}"
            ) from exc
        if img is None or img.size == 0:
            raise SourceError(f"{where}: cannot decode a CompressedImage of format {fmt!r}")
        if img.dtype != np.uint8:
            img = (img // 257).astype(np.uint8)
        channels = 1 if img.ndim == 2 else img.shape[2]
        codes = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}
        return np.asarray(cv2.cvtColor(img, codes[channels]))
    encoding = str(msg.encoding)
    if msg.width == 0 or msg.height == 0:
        raise SourceError(f"{where}: an image is {msg.height}x{msg.width} pixels (empty)")
    try:
        img = message_to_cvimage(_unpadded(msg, where), "rgb8")
    except (ImageError, cv2.error, ValueError, TypeError) as exc:
        raise SourceError(
            f"{where}: unsupported image encoding {encoding!r} ({_first_line(exc)}); "
            "supported: rgb8, bgr8, mono8, rgba8, bgra8 and their 16-bit, Bayer and YUV kin"
        ) from exc
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise SourceError(f"{where}: image encoding {encoding!r} does not convert to RGB")
    return img


def _unpadded(msg: Any, where: str) -> Any:
    """Drop row padding (step > width * pixel size), which rosbags-image does not expect."""
    _, _, typestr, channels = to_cvtype(str(msg.encoding))
    row = msg.width * channels * np.dtype(typestr).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < row or data.size < msg.step * msg.height:
        raise SourceError(
            f"{where}: image data ({data.size} bytes, step {msg.step}) is too short for "
            f"{msg.height}x{msg.width} {msg.encoding}"
        )
    if msg.step == row:
        return msg
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    return replace(msg, data=np.ascontiguousarray(rows).ravel(), step=row)


@dataclass(frozen=True)
class _Leaf:
    """One field of a vector: an attribute path, maybe a JointState field ordered by name."""

    get: Callable[[Any], Any]
    label: str
    joint: bool = False


class _Vector:
    """Turns messages of one topic into float vectors with one layout across all bags."""

    def __init__(self, role: str, spec: str | None, joints: list[str] | None) -> None:
        self.role = role
        self.spec = spec
        self.joints = list(joints) if joints else None
        self.dim: int | None = None
        self.labels: list[str] = []
        self._names: tuple[str, ...] | None = None
        self._index: list[int] | None = None

    def plan(self, fielddefs: dict[str, Any], msgtype: str, where: str) -> list[_Leaf]:
        """The leaves of `spec` (or the type's default) for `msgtype`, checked statically."""
        spec = self.spec or DEFAULT_FIELDS.get(msgtype)
        if spec is None:
            leaves = self._leaves(fielddefs, (Nodetype.NAME, msgtype), (), "")
        else:
            leaves = []
            for term in (t.strip() for t in spec.split("+")):
                if msgtype == JOINT_STATE and term in JOINT_FIELDS:
                    leaves.append(_Leaf(attrgetter(term), term, joint=True))
                    continue
                path, desc = _resolve(fielddefs, msgtype, term, where)
                found = self._leaves(fielddefs, desc, path, term)
                if not found:
                    raise SourceError(f"{where}: field {term!r} of {msgtype} holds no numbers")
                leaves += found
        if not leaves:
            raise SourceError(
                f"{where}: {msgtype} has no numeric fields; choose fields with "
                f"--{self.role}-field ({self.role}_field)"
            )
        return leaves

    def _leaves(
        self, fielddefs: dict[str, Any], desc: Any, path: tuple[str, ...], label: str
    ) -> list[_Leaf]:
        """Numeric leaves under a field, in declaration order; headers and text are skipped."""
        kind, detail = desc
        if kind == Nodetype.NAME:
            if detail == HEADER:
                return []
            out = []
            for name, sub in fielddefs[detail][1]:
                out += self._leaves(fielddefs, sub, (*path, name), f"{label}.{name}".lstrip("."))
            return out
        if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            kind, detail = detail[0]
        if kind == Nodetype.BASE and detail[0] in NUMERIC:
            return [_Leaf(attrgetter(".".join(map(normalize_fieldname, path))), label)]
        return []  # text, lists of messages: no fixed numeric layout

    def extract(self, msg: Any, leaves: list[_Leaf]) -> np.ndarray | None:
        """The vector of one message, or None for a JointState message lacking joints."""
        parts = []
        for leaf in leaves:
            value = np.asarray(leaf.get(msg), dtype=np.float64).ravel()
            if leaf.joint:
                ordered = self._by_joint(msg.name, value)
                if ordered is None:
                    return None
                value = ordered
            parts.append(value)
        vec = np.concatenate(parts) if len(parts) > 1 else parts[0]
        if self.dim is None:
            self.dim = len(vec)
            self.labels = self._labels(msg, leaves)
        return vec

    def _by_joint(self, names: Sequence[str], values: np.ndarray) -> np.ndarray | None:
        names = tuple(names) or tuple(f"joint{i}" for i in range(len(values)))  # unnamed
        if len(values) != len(names):
            return None  # e.g. an empty velocity array
        if self.joints is None:
            self.joints = list(names)
        if names != self._names:
            pos = {n: i for i, n in enumerate(names)}
            if any(j not in pos for j in self.joints):
                return None
            self._names, self._index = names, [pos[j] for j in self.joints]
        return values[self._index]

    def _labels(self, msg: Any, leaves: list[_Leaf]) -> list[str]:
        out: list[str] = []
        for leaf in leaves:
            if leaf.joint:
                out += [f"{j}.{leaf.label}" for j in self.joints or []]
                continue
            value = np.asarray(leaf.get(msg))
            out += (
                [leaf.label]
                if value.ndim == 0
                else [f"{leaf.label}[{i}]" for i in range(value.size)]
            )
        return out


def _resolve(
    fielddefs: dict[str, Any], msgtype: str, term: str, where: str
) -> tuple[tuple[str, ...], Any]:
    """Follow a dotted field path. A first name that is not a field is looked up in a stamped
    message's one payload field, so 'linear' of a TwistStamped is 'twist.linear'."""
    path: list[str] = []
    current = msgtype
    parts = term.split(".")
    for i, part in enumerate(parts):
        fields = fielddefs[current][1]
        found = _field(fields, part)
        if found is None and i == 0:
            payload = [(n, d) for n, d in fields if d != (Nodetype.NAME, HEADER)]
            if len(payload) == 1 and payload[0][1][0] == Nodetype.NAME:
                path.append(payload[0][0])
                current = payload[0][1][1]
                fields = fielddefs[current][1]
                found = _field(fields, part)
        if found is None:
            names = ", ".join(n for n, _ in fields)
            raise SourceError(f"{where}: {current} has no field {part!r} (fields: {names})")
        name, desc = found
        path.append(name)
        if i < len(parts) - 1:
            if desc[0] != Nodetype.NAME:
                raise SourceError(f"{where}: field {part!r} of {current} is not a message")
            current = desc[1]
    return tuple(path), desc


def _field(fields: list[Any], name: str) -> tuple[str, Any] | None:
    """A field by exact name, else by its unique case-insensitive name (ROS1 CameraInfo 'K')."""
    exact = [(n, d) for n, d in fields if n == name]
    loose = [(n, d) for n, d in fields if n.lower() == name.lower()]
    return exact[0] if exact else loose[0] if len(loose) == 1 else None


# ---------------------------------------------------------------------------------------------
# Importing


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


@dataclass
class BagImportReport:
    out: Path
    episodes: list[EpisodeReport]
    sha256: str
    arrays: dict[str, Any]  # data/<name> -> topic, shape, field labels

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)

    @property
    def dropped(self) -> int:
        return sum(e.dropped for e in self.episodes)

    def summary(self) -> str:
        lost = sum(sum(e.lost.values()) for e in self.episodes)
        kept = sum(sum(e.nonfinite.values()) for e in self.episodes)
        extra = (f", {lost} unreadable messages" if lost else "") + (
            f", {kept} non-finite values kept" if kept else ""
        )
        return f"{len(self.episodes)} episodes, {self.frames} frames, {self.dropped} dropped{extra}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "dropped": self.dropped,
            "episodes": [asdict(e) for e in self.episodes],
            "arrays": self.arrays,
        }


@dataclass
class _Stream:
    role: str
    topic: str
    conns: list[Connection]
    stamp: dict[str, StampFn | None]  # per message type
    leaves: dict[str, list[_Leaf]] | None  # per message type; None for the image


def check_config(cfg: BagSourceConfig) -> None:
    """Reject a config that cannot work before any bag is read."""
    if not cfg.action_topic:
        raise ConfigError(
            "bags: no action topic: an imported store must have data/action (schema v1); pass "
            "--action-topic (params: action_topic), e.g. the end-effector velocity commands"
        )
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", cfg.image_key) or cfg.image_key in (
        "state",
        "action",
    ):
        raise ConfigError(f"bags: image_key {cfg.image_key!r} is not a usable array name")
    parse_size(cfg.size)
    for name in ("state_field", "action_field"):
        spec = getattr(cfg, name)
        if spec is not None and not all(t.strip() for t in spec.split("+")):
            raise ConfigError(f"bags: {name} {spec!r}: empty field in the '+'-joined list")
    if cfg.joint_names is not None and (
        not cfg.joint_names or len(set(cfg.joint_names)) != len(cfg.joint_names)
    ):
        raise ConfigError("bags: joint_names must be a non-empty list of distinct names")


def _topics(cfg: BagSourceConfig) -> dict[str, str]:
    pairs = {"image": cfg.image_topic, "state": cfg.state_topic, "action": cfg.action_topic}
    return {role: topic for role, topic in pairs.items() if topic}


def _streams(
    reader: AnyReader, bag: Bag, cfg: BagSourceConfig, vectors: dict[str, _Vector]
) -> dict[str, _Stream]:
    """Resolve each role's topic, then check types and fields; reads no message."""
    found = {role: _topic_conns(reader, bag, role, topic) for role, topic in _topics(cfg).items()}
    streams = {}
    for role, conns in found.items():
        where = f"{bag.path}: {conns[0].topic}"
        for conn in conns:
            _ensure_type(reader, bag, conn)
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
        stamp = {t: _stamp_reader(defs, t, bag.ros2) for t in types}
        streams[role] = _Stream(role, conns[0].topic, conns, stamp, leaves)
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


def _choose_clock(
    reader: AnyReader, bag: Bag, streams: dict[str, _Stream], cfg: BagSourceConfig
) -> tuple[bool, int, list[str]]:
    """Header or log clock for this episode, from each stream's first message; and t0."""
    notes: list[str] = []
    firsts: dict[str, tuple[int, int | None]] = {}
    for role, s in streams.items():
        it = _messages(reader, s.conns, bag)
        first = next(it, None)
        it.close()
        if first is None:
            raise SourceError(f"{bag.path}: {s.topic} has no messages")
        conn, now, raw = first
        fn = s.stamp[conn.msgtype]
        firsts[role] = (now, _stamp_ns(*fn(raw)) if fn else None)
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
    use_header = cfg.clock == "header" and not notes
    t0 = max(h if use_header and h is not None else now for now, h in firsts.values())
    return use_header, t0, notes


def _read_episode(
    reader: AnyReader,
    bag: Bag,
    streams: dict[str, _Stream],
    cfg: BagSourceConfig,
    vectors: dict[str, _Vector],
    sink: _Sink,
    bar: tqdm,
) -> EpisodeReport:
    use_header, t0, notes = _choose_clock(reader, bag, streams, cfg)
    sink.t0 = t0
    tol = round(cfg.tolerance * 1e9)
    aligner = Aligner(
        list(streams),
        t0,
        period=round(1e9 / cfg.fps),
        tolerance=tol,
        # How long a stalled stream holds frames back: bounded, so that memory is too.
        slack=min(tol, MAX_SLACK_NS) if use_header else 0,
        fail_on_gap=cfg.on_gap == "fail",
    )
    read: Counter[int] = Counter()  # messages read per connection, against the declared counts
    by_topic: dict[str, list[_Stream]] = {}
    conns: dict[int, Connection] = {}
    for s in streams.values():
        by_topic.setdefault(s.topic, []).append(s)
        conns.update({id(c): c for c in s.conns})
    bad: Counter[str] = Counter()
    skipped: Counter[str] = Counter()
    delay: dict[str, int] = {}  # per role: log time - header stamp of its latest message

    def clock(s: _Stream, conn: Connection, raw: bytes, now: int) -> int:
        if not use_header:
            return now
        fn = s.stamp[conn.msgtype]
        stamp = _stamp_ns(*fn(raw)) if fn else None
        if stamp is None:  # a later invalid stamp: log time, on the header clock's scale
            if cfg.on_bad_stamp == "fail":
                raise SourceError(
                    f"{bag.path}: {s.topic}: invalid header stamp at log time "
                    f"{now / 1e9:.3f}; pass --on-bad-stamp log to use log time"
                )
            bad[s.topic] += 1
            return now - delay.get(s.role, 0)
        delay[s.role] = now - stamp
        return stamp

    bar.set_postfix_str(bag.name)
    try:
        for conn, now, raw in _messages(reader, list(conns.values()), bag):
            read[id(conn)] += 1
            msg = None
            for s in by_topic[conn.topic]:
                t = clock(s, conn, raw, now)
                value: Any = (raw, conn)  # images: decoded only if a frame uses them
                if s.leaves is not None:
                    msg = msg if msg is not None else _deserialize(reader, raw, conn, bag)
                    value = vectors[s.role].extract(msg, s.leaves[conn.msgtype])
                    if value is None:
                        skipped[s.topic] += 1
                        continue
                    _check_dim(vectors[s.role], value, f"{bag.path}: {s.topic}")
                k = aligner.k
                for g, values in aligner.push(s.role, t, now, value):
                    sink.frame(g, values)
                bar.update(aligner.k - k)
        for g, values in aligner.finish():
            sink.frame(g, values)
    except GapError as gap:
        s = streams[gap.role]
        raise SourceError(
            f"{bag.path}: {s.topic} has no message within {cfg.tolerance:g} s of grid time "
            f"{(gap.t - t0) / 1e9:.3f} s (its latest is {gap.age / 1e9:.3f} s old); raise "
            "--tolerance, or pass --on-gap drop to drop such frames"
        ) from None
    lost = _lost(bag, list(conns.values()), read, cfg)
    if aligner.frames == 0:
        raise SourceError(_why_empty(bag, streams, aligner, t0))
    for topic, n in lost.items():
        notes.append(f"{topic}: {n} messages declared in the bag's index could not be read")
    for topic, n in bad.items():
        notes.append(f"{topic}: {n} invalid header stamps replaced by log time")
    for topic, n in skipped.items():
        notes.append(f"{topic}: {n} messages without every joint (or value) skipped")
    for label, counter in (("out of order", aligner.backwards), ("late", aligner.late)):
        for role, n in counter.items():
            notes.append(f"{streams[role].topic}: {n} messages {label} on the aligned clock")
    return EpisodeReport(
        name=bag.name,
        path=str(bag.path),
        frames=aligner.frames,
        dropped=aligner.dropped,
        clock="header" if use_header else "log",
        start_ns=t0,
        warnings=notes,
        lost=lost,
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


def _check_dim(vector: _Vector, value: np.ndarray, where: str) -> None:
    if len(value) != vector.dim:
        raise SourceError(
            f"{where}: a message gives {len(value)} {vector.role} values, earlier ones gave "
            f"{vector.dim}; choose fields of a fixed size (--{vector.role}-field)"
        )


def _why_empty(bag: Bag, streams: dict[str, _Stream], aligner: Aligner, t0: int) -> str:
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


def _at(where: str) -> Callable[[int], str]:
    return lambda row: where


class _Sink:
    """Appends aligned frames to the store; arrays are declared from the first frame.

    Vectors pass the importers' one non-finite policy (`NonFinite`), and an episode may make
    at most `MAX_FRAMES_PER_IMAGE` frames per image message (a far-off stamp with a huge
    tolerance would otherwise repeat one image for years of grid)."""

    def __init__(self, writer: StoreWriter, cfg: BagSourceConfig) -> None:
        self.writer = writer
        self.key = cfg.image_key
        self.size = parse_size(cfg.size)
        self.fps = cfg.fps
        self.shape: tuple[int, ...] | None = None
        self.native: tuple[int, int] | None = None
        self.reader: AnyReader | None = None
        self.bag: Bag | None = None
        self.last: tuple[bytes, np.ndarray] | None = None  # one image decoded per message
        self.finite = NonFinite(cfg.on_nonfinite)
        self.topics = {"state": cfg.state_topic, "action": cfg.action_topic}
        self.frames = self.limit = self.images = self.t0 = 0

    def begin(self, reader: AnyReader, bag: Bag, images: int) -> None:
        self.reader, self.bag, self.last = reader, bag, None
        self.finite = NonFinite(self.finite.policy)
        self.images = images
        self.frames, self.limit = 0, max(MIN_FRAME_LIMIT, MAX_FRAMES_PER_IMAGE * images)

    def frame(self, g: int, values: dict[str, Any]) -> None:
        raw, conn = values["image"]
        assert self.reader is not None and self.bag is not None
        self.frames += 1
        if self.frames > self.limit:
            raise SourceError(
                f"{self.bag.path}: --fps {self.fps:g} makes more than {self.limit} frames of "
                f"{self.images} images; lower --fps or --tolerance, "
                "or look for a message whose time stamp is far from the others (s2 bags info)"
            )
        if self.last is None or self.last[0] is not raw:
            where = f"{self.bag.path}: {conn.topic}"
            msg = _deserialize(self.reader, raw, conn, self.bag)
            self.last = (raw, self._sized(decode_image(msg, where), where))
        img = self.last[1]
        with np.errstate(over="ignore"):  # beyond float32: inf, which `finite` reports
            vectors = {
                r: values[r][None].astype(np.float32) for r in ("state", "action") if r in values
            }
        for role, rows in vectors.items():
            where = f"{self.bag.path}: {self.topics[role]} at grid time {(g - self.t0) / 1e9:.3f} s"
            self.finite.check(role, rows, _at(where))
        if self.shape is None:
            self.shape = img.shape
            self.writer.add_array(self.key, img.shape, np.uint8)
            for role, rows in vectors.items():
                self.writer.add_array(role, rows.shape[1:], np.float32)
        self.writer.append(self.key, img[None])
        for role, rows in vectors.items():
            self.writer.append(role, rows)

    def _sized(self, img: np.ndarray, where: str) -> np.ndarray:
        h, w = img.shape[:2]
        if self.size is not None:
            if (h, w) == self.size:
                return img
            shrink = h * w > self.size[0] * self.size[1]
            method = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            return np.asarray(cv2.resize(img, self.size[::-1], interpolation=method))
        if self.native is None:
            self.native = (h, w)
        elif (h, w) != self.native:
            raise SourceError(
                f"{where}: an image is {h}x{w}, earlier ones were "
                f"{self.native[0]}x{self.native[1]}; pass --size HxW (size: HxW) to resize all"
            )
        return img


def import_source(
    cfg: BagSourceConfig,
    out: str | Path,
    *,
    inputs: Sequence[Path] | None = None,
    force: bool = False,
    progress: bool = False,
) -> BagImportReport:
    """The importer shape every source kind shares: config section, inputs (default
    `cfg.path`: a bag or a folder of bags), output path."""
    paths = [Path(p) for p in inputs] if inputs else [Path(cfg.path)]
    return import_bags(paths, Path(out), cfg, force=force, progress=progress)


def import_bags(
    paths: Sequence[Path],
    out: Path,
    cfg: BagSourceConfig,
    *,
    force: bool = False,
    progress: bool = False,
) -> BagImportReport:
    """Import bags (files, ROS2 folders or source folders) as the episodes of one store.

    Every bag is checked first (topics, types, fields, first stamps), so most bad input fails
    before anything is written; a failure later removes the partial store. `cfg.path` is not
    used: `paths` say where the bags are.
    """
    out = Path(out)
    cfg = parse_section(BagSourceConfig, asdict(cfg), "bags")  # one validation, flags or params
    check_config(cfg)
    check_output(out, inputs=paths, force=force)
    bags = find_bags(paths)
    with tempfile.TemporaryDirectory(prefix="s2-bags-") as tmp:
        stager = Stager(Path(tmp))
        probe = _vectors(cfg)
        grid = 0  # frames expected, for the progress bar
        for bag in bags:
            with _open(bag, stager) as reader:
                _choose_clock(reader, bag, _streams(reader, bag, cfg, probe), cfg)
                grid += round(max(0, reader.duration) / 1e9 * cfg.fps) + 1
        hasher = BackgroundDigests([f for bag in bags for f in bag.files], "a bag file")
        bar = tqdm(total=grid, desc="import bags", unit="frame", disable=not progress)
        try:
            result = _write(bags, out, cfg, stager, hasher, force=force, bar=bar)
        finally:
            hasher.close()
            bar.close()
    for episode in result.episodes:  # after the progress bar, so each is a line of its own
        for note in episode.warnings:
            log.warning("%s: %s", episode.name, note)
    log.info("%s: %s", out, result.summary())
    return result


def _vectors(cfg: BagSourceConfig) -> dict[str, _Vector]:
    return {
        "state": _Vector("state", cfg.state_field, cfg.joint_names),
        "action": _Vector("action", cfg.action_field, cfg.joint_names),
    }


def _write(
    bags: list[Bag],
    out: Path,
    cfg: BagSourceConfig,
    stager: Stager,
    hasher: BackgroundDigests,
    *,
    force: bool,
    bar: tqdm,
) -> BagImportReport:
    vectors = _vectors(cfg)
    episodes = []
    topics: dict[str, str] = {}
    inputs = [b.path for b in bags]
    with StoreWriter(out, "imported", force=force, inputs=inputs, storage=cfg.storage) as writer:
        sink = _Sink(writer, cfg)
        for bag in bags:
            with _open(bag, stager) as reader:
                streams = _streams(reader, bag, cfg, vectors)
                topics.update({r: s.topic for r, s in streams.items()})
                sink.begin(reader, bag, sum(c.msgcount for c in streams["image"].conns))
                report = _read_episode(reader, bag, streams, cfg, vectors, sink, bar)
                report.nonfinite = sink.finite.report()
            writer.end_episode()
            if bag.note:
                report.warnings.insert(0, bag.note)
            episodes.append(report)
        bar.total = bar.n  # the estimate from durations, corrected
        bar.refresh()
        arrays: dict[str, Any] = {
            cfg.image_key: {"topic": topics["image"], "shape": list(sink.shape or ())}
        }
        for role in ("state", "action"):
            if role in topics:
                arrays[role] = {"topic": topics[role], "fields": vectors[role].labels}
        writer.set_meta(schema.EPISODE_NAME, np.array([e.name for e in episodes], dtype=str))
        digests = hasher.digests()
        for bag, episode in zip(bags, episodes, strict=True):
            files = sorted(f.resolve() for f in bag.files)
            episode.sha256 = combined_sha256([digests[f] for f in files])
        sha256 = combined_sha256([digests[f] for f in hasher.files])
        result = BagImportReport(out, episodes, sha256, arrays)
        writer.commit(
            schema.provenance(
                params=asdict(cfg),
                source={
                    "kind": "bags",
                    "paths": [str(b.path) for b in bags],
                    "sha256": result.sha256,
                },
                cameras=[cfg.image_key],
                import_report=result.to_dict(),
            )
        )
    return result


# ---------------------------------------------------------------------------------------------
# Describing bags


def bag_info(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """Per bag: every topic's type, count, rate, time span and stamps, to pick topics from.

    Reads every message once (without deserializing, but for one image per image topic).
    """
    out = []
    with tempfile.TemporaryDirectory(prefix="s2-bags-") as tmp:
        stager = Stager(Path(tmp))
        for bag in find_bags(paths):
            try:
                with _open(bag, stager) as reader:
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
    for conn, now, raw in _messages(reader, [], bag):
        t = topics[conn.topic]
        key = (conn.topic, conn.msgtype)
        if key not in stamps:
            stamps[key] = _stamp_reader(defs, conn.msgtype, bag.ros2)
        rel = (now - start) / 1e9
        t["count"] += 1
        t["first_s"] = rel if t["first_s"] is None else t["first_s"]
        t["last_s"] = rel
        if fn := stamps[key]:
            t["header"] = True
            stamp = _stamp_ns(*fn(raw))
            if stamp is None:
                t["bad_stamps"] += 1
            else:
                lag[conn.topic] += now - stamp
        if t["image"] is None and conn.msgtype in IMAGE_TYPES:
            t["image"] = _describe_image(reader, raw, conn, bag)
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


def _describe_image(reader: AnyReader, raw: bytes, conn: Connection, bag: Bag) -> str:
    try:
        msg = _deserialize(reader, raw, conn, bag)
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
