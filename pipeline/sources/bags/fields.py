"""Message fields as vectors: which numeric fields make a state or action, in one layout.

A field spec is '+'-joined dotted paths (`position+velocity` of a JointState, `linear+angular`
of a Twist[Stamped], `wrench.force`, ...); without one, a type's documented default, else every
numeric field in declaration order. Specs are checked against the types' definitions before
any message is read. JointState fields are ordered by joint name (`joint_names`, or the first
message's), so bags whose publishers list the joints differently give one layout; a message
lacking a joint is skipped, and one whose names cannot order its values (none, an empty or a
repeated name) is refused (`joint_names` names the joints of unnamed messages, in their
order). Every vector of a topic must keep the first one's length.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys.base import normalize_fieldname

from pipeline.errors import SourceError
from pipeline.sources.bags.reading import HEADER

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


@dataclass(frozen=True)
class Leaf:
    """One field of a vector: an attribute path, maybe a JointState field ordered by name."""

    get: Callable[[Any], Any]
    label: str
    joint: bool = False


class Vector:
    """Turns messages of one topic into float vectors with one layout across all bags."""

    def __init__(self, role: str, spec: str | None, joints: list[str] | None) -> None:
        self.role = role
        self.spec = spec
        self.joints = list(joints) if joints else None
        self.given = list(joints) if joints else None  # joint_names, as configured
        self._checked: tuple[str, ...] | None = None  # the last joint names found usable
        self.dim: int | None = None
        self.labels: list[str] = []
        self._names: tuple[str, ...] | None = None
        self._index: list[int] | None = None

    def plan(self, fielddefs: dict[str, Any], msgtype: str, where: str) -> list[Leaf]:
        """The leaves of `spec` (or the type's default) for `msgtype`, checked statically."""
        spec = self.spec or DEFAULT_FIELDS.get(msgtype)
        if spec is None:
            leaves = self._leaves(fielddefs, (Nodetype.NAME, msgtype), (), "")
        else:
            leaves = []
            for term in (t.strip() for t in spec.split("+")):
                if msgtype == JOINT_STATE and term in JOINT_FIELDS:
                    leaves.append(Leaf(attrgetter(term), term, joint=True))
                    continue
                path, desc = resolve(fielddefs, msgtype, term, where)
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
    ) -> list[Leaf]:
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
            return [Leaf(attrgetter(".".join(map(normalize_fieldname, path))), label)]
        return []  # text, lists of messages: no fixed numeric layout

    def extract(self, msg: Any, leaves: list[Leaf], where: str) -> np.ndarray | None:
        """The vector of one message, or None for a JointState message lacking joints."""
        parts = []
        for leaf in leaves:
            value = np.asarray(leaf.get(msg), dtype=np.float64).ravel()
            if leaf.joint:
                ordered = self._by_joint(msg.name, value, where)
                if ordered is None:
                    return None
                value = ordered
            parts.append(value)
        vec = np.concatenate(parts) if len(parts) > 1 else parts[0]
        if self.dim is None:
            self.dim = len(vec)
            self.labels = self._labels(msg, leaves)
        return vec

    def _by_joint(self, names: Sequence[str], values: np.ndarray, where: str) -> np.ndarray | None:
        names = tuple(names)
        if not names and self.given:  # unnamed joints: named by joint_names, in their order
            names = tuple(self.given)
        elif names != self._checked:
            _check_joint_names(names, where)
            self._checked = names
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

    def _labels(self, msg: Any, leaves: list[Leaf]) -> list[str]:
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


def _check_joint_names(names: tuple[str, ...], where: str) -> None:
    """A JointState's values are ordered by joint name: names that cannot order them (none,
    an empty one, one twice) are refused, not guessed at."""
    if not names:
        raise SourceError(
            f"{where}: a JointState message lists no joint names, so its values cannot be "
            "ordered by joint; name the joints in the order they are published with "
            "--joint-names (joint_names)"
        )
    if any(not n.strip() for n in names):
        raise SourceError(
            f"{where}: a JointState message lists an empty joint name ({list(names)!r:.120}); "
            "fix the publisher's joint names"
        )
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise SourceError(
            f"{where}: a JointState message names the joint {twice!r:.60} twice, so its values "
            "cannot be ordered by joint; fix the publisher's joint names"
        )


def resolve(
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


def check_dim(vector: Vector, value: np.ndarray, where: str) -> None:
    if len(value) != vector.dim:
        raise SourceError(
            f"{where}: a message gives {len(value)} {vector.role} values, earlier ones gave "
            f"{vector.dim}; choose fields of a fixed size (--{vector.role}-field)"
        )
