"""Reading params.yaml's bytes into plain data, safely, whatever the file holds.

`yaml.safe_load` alone accepts what a hand-edited or hostile file can do to a reader:
duplicate keys (the last silently wins), an alias bomb (a few lines whose aliases expand to
billions of values: cheap to load as shared objects, but walking or printing them hangs while
memory grows), recursive aliases, nesting deep enough to exhaust the stack, bytes that are not
UTF-8. Here the text is decoded strictly, the YAML composed into nodes, duplicate keys refused,
the size the aliases expand to and the depth bounded on the node graph, and only then are
Python values built. Every problem is one `ConfigError` naming the file and the line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from pipeline.errors import ConfigError

MAX_NODES = 100_000  # values after expanding aliases: params.yaml has a few hundred
MAX_DEPTH = 64  # nesting levels: params.yaml has three or four


class _Loader(yaml.SafeLoader):
    """SafeLoader refusing duplicate keys (merge keys `<<` keep their documented meaning)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, yaml.Node] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
            except TypeError:  # an unhashable key: SafeLoader's own error says so
                break
            if duplicate:
                raise ConfigError(
                    f"line {key_node.start_mark.line + 1}: duplicate key {_short(key)} "
                    f"(first at line {seen[key].start_mark.line + 1}); keep one of them"
                )
            seen[key] = key_node
        return super().construct_mapping(node, deep=deep)


def _short(value: Any, width: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def _check_size(root: yaml.Node) -> None:
    """Expanded size and depth of the node graph, counting each alias use; refuse cycles."""
    sizes: dict[int, int] = {}
    depths: dict[int, int] = {}
    active: set[int] = set()

    def walk(node: yaml.Node, depth: int) -> int:
        if depth > MAX_DEPTH:
            raise ConfigError(f"line {node.start_mark.line + 1}: nested deeper than {MAX_DEPTH}")
        key = id(node)
        if key in sizes and depths[key] + depth <= MAX_DEPTH:
            return sizes[key]
        if key in active:
            raise ConfigError(f"line {node.start_mark.line + 1}: an alias refers to itself")
        active.add(key)
        total, below = 1, 0
        if isinstance(node, yaml.SequenceNode):
            children: list[yaml.Node] = list(node.value)
        elif isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
        else:
            children = []
        for child in children:
            total += walk(child, depth + 1)
            below = max(below, depths.get(id(child), 0) + 1)
            if total > MAX_NODES:
                raise ConfigError(
                    f"line {node.start_mark.line + 1}: its aliases expand to more than "
                    f"{MAX_NODES} values; write the values out instead"
                )
        active.discard(key)
        sizes[key], depths[key] = total, below
        return total

    walk(root, 0)


def load_yaml(path: Path, data: bytes) -> Any:
    """The plain data of params.yaml's bytes; one ConfigError (with the file) on any problem."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ConfigError(
            f"{path}: line {line}: byte 0x{data[exc.start]:02x} is not UTF-8 text; save the "
            "file as UTF-8"
        ) from None
    loader = None
    try:
        loader = _Loader(text)  # the reader checks the characters here already
        root = loader.get_single_node()
        if root is None:
            return None
        _check_size(root)
        return loader.construct_document(root)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to read") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}".replace("\n", " ")) from None
    finally:
        if loader is not None:
            loader.dispose()
