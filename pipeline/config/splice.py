"""Setting one entry of a top-level mapping of params.yaml as a text edit: every other byte kept.

A YAML round trip (load, change, dump) rewrites what it did not change: ruamel.yaml writes an
explicit `camera: null` as `camera:`, and other dumpers drop comments, quotes or flow maps. So
an edit here is a splice of the file's text: the parser's events give where each node starts
and ends, and the new entry is inserted after the section's last entry (or replaces the old
entry's value) in the style of its neighbours: a flow map `{...}` beside flow maps, a block
beside blocks, each string quoted as the same key of the neighbour before it is. Lines before
and after keep every byte, line endings (CRLF) included.

The caller checks the result (`pipeline.config.edit`): it must read back as the old data with
the one entry set, or the edit is refused; a layout this does not handle is never written.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import yaml


@dataclass
class _Node:
    """A node of the event stream with the character offsets of its text."""

    kind: str  # "map", "seq", "scalar", "alias"
    start: int
    end: int  # a block collection's is where its parent resumes; see `_content_end`
    flow: bool = False
    style: str | None = None  # a scalar's: None (plain), "'", '"', "|", ">"
    value: str | None = None  # a scalar's text
    items: list[Any] = field(default_factory=list)  # map: (key, value) pairs; seq: nodes


def _tree(text: str) -> _Node | None:
    """The document's root node, built from PyYAML's events (aliases stay aliases)."""
    stack: list[_Node] = []
    pending: list[_Node | None] = []  # per open map: its key awaiting a value
    root: _Node | None = None

    def attach(node: _Node) -> None:
        nonlocal root
        if not stack:
            root = node
            return
        parent = stack[-1]
        if parent.kind == "seq":
            parent.items.append(node)
        elif pending[-1] is None:
            pending[-1] = node
        else:
            parent.items.append((pending[-1], node))
            pending[-1] = None

    for ev in yaml.parse(text, Loader=yaml.SafeLoader):
        assert ev.start_mark is not None and ev.end_mark is not None  # a parser's events
        start, end = ev.start_mark.index, ev.end_mark.index
        if isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            kind = "map" if isinstance(ev, yaml.MappingStartEvent) else "seq"
            node = _Node(kind, start, end, flow=bool(ev.flow_style))
            attach(node)
            stack.append(node)
            pending.append(None)
        elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            stack.pop().end = end
            pending.pop()
        elif isinstance(ev, yaml.ScalarEvent):
            attach(_Node("scalar", start, end, style=ev.style, value=ev.value))
        elif isinstance(ev, yaml.AliasEvent):
            attach(_Node("alias", start, end))
    return root


def _content_end(text: str, node: _Node) -> int:
    """Where the node's own text ends: a block collection's last child's end, without the
    line breaks a block scalar (`|`) takes with it."""
    if node.kind in ("map", "seq") and not node.flow and node.items:
        last = node.items[-1]
        return _content_end(text, last[1] if node.kind == "map" else last)
    end = node.end
    while end > node.start and text[end - 1] in " \t\r\n":
        end -= 1
    return end


def _line_start(text: str, pos: int) -> int:
    return text.rfind("\n", 0, pos) + 1


def _after_line(text: str, pos: int, nl: str) -> tuple[int, str]:
    """The offset just past the line holding `pos`, and what to put before an insertion there
    (a line break when the file's last line has none)."""
    found = text.find("\n", pos)
    return (len(text), nl) if found < 0 else (found + 1, "")


_NULLS = ("", "~", "null", "Null", "NULL")  # a plain scalar YAML reads as null


class _Dumper(yaml.SafeDumper):
    pass


class _Styled(str):
    style: str | None = None


def _represent_styled(dumper: yaml.SafeDumper, data: _Styled) -> yaml.ScalarNode:
    # The emitter falls back to a style that can hold the text (plain -> '' -> "").
    return dumper.represent_scalar("tag:yaml.org,2002:str", str(data), style=data.style)


_Dumper.add_representer(_Styled, _represent_styled)


def _styled(value: Any, style: str | None) -> Any:
    if isinstance(value, str):
        s = _Styled(value)
        s.style = style if style in ("'", '"') else None
        return s
    if isinstance(value, list):
        return [_styled(v, style) for v in value]
    return value


def _flow_value(value: Any) -> str:
    """A value as flow-context YAML (what is plain there is plain in a block too)."""
    out = yaml.dump(
        [value], Dumper=_Dumper, default_flow_style=True, width=float("inf"), allow_unicode=True
    ).strip()
    assert out.startswith("[") and out.endswith("]"), out
    return out[1:-1]


def _key_styles(sibling: _Node | None) -> dict[str, str | None]:
    """How the neighbour quotes each of its keys' strings (a list: its first item's)."""
    styles: dict[str, str | None] = {}
    if sibling is None or sibling.kind != "map":
        return styles
    for key, value in sibling.items:
        if key.kind != "scalar" or key.value is None:
            continue
        if value.kind == "seq" and value.items and value.items[0].kind == "scalar":
            value = value.items[0]
        if value.kind == "scalar":
            styles[key.value] = value.style
    return styles


def _pairs(entry: dict[str, Any], styles: dict[str, str | None]) -> list[str]:
    return [f"{k}: {_flow_value(_styled(v, styles.get(k)))}" for k, v in entry.items()]


def _flow_map(entry: dict[str, Any], styles: dict[str, str | None]) -> str:
    return "{" + ", ".join(_pairs(entry, styles)) + "}"


def _block_indent(text: str, node: _Node) -> int | None:
    """The column of a block mapping's keys."""
    if node.kind != "map" or node.flow or not node.items:
        return None
    start = node.items[0][0].start
    return start - _line_start(text, start)


def set_entry(text: str, section: str, name: str, entry: dict[str, Any]) -> str:
    """`text` with `<section>.<name>` set to the mapping `entry` (added after the section's
    last entry, or replacing the value of an existing one); every other byte as it was.
    Keys of `entry` are plain words; its values strings, numbers or lists of them."""
    nl = "\r\n" if "\r\n" in text else "\n"
    root = _tree(text)
    if root is None or root.kind != "map" or root.flow:
        raise ValueError("the file is not a block mapping of sections")
    pair = next(((k, v) for k, v in root.items if k.kind == "scalar" and k.value == section), None)
    indent = next((i for _, v in root.items if (i := _block_indent(text, v)) is not None), 2)
    if pair is None:  # a new section at the end of the file
        lead = "" if not text or text.endswith("\n") else nl
        return f"{text}{lead}{section}:{nl}{' ' * indent}{name}: {_flow_map(entry, {})}{nl}"
    key, body = pair
    if body.kind == "scalar" and body.style is None and body.value in _NULLS:
        if body.start == body.end:  # `section:` with nothing after it: the entry goes below
            at, lead = _after_line(text, key.end, nl)
            line = f"{' ' * indent}{name}: {_flow_map(entry, {})}{nl}"
            return text[:at] + lead + line + text[at:]
        one = "{" + f"{name}: {_flow_map(entry, {})}" + "}"  # the scalar alone: after any
        return text[: body.end - len(body.value)] + one + text[body.end :]  # anchor (`&v`)
    if body.kind != "map":
        raise ValueError(f"{section} is not a mapping")
    entries = [(k, v) for k, v in body.items if k.kind == "scalar" and k.value != "<<"]
    old = next((v for k, v in entries if k.value == name), None)
    sibling = entries[-1][1] if entries else None
    if old is not None:  # replace the value, in its own style
        styles = _key_styles(old)
        if old.kind == "map" and not old.flow and old.items:  # from its first key: an
            start = old.items[0][0].start  # anchor (`rice: &r`) stays on the key's line
            col = start - _line_start(text, start)
            new = (nl + " " * col).join(_pairs(entry, styles))
        else:
            start = text.find("{", old.start) if old.kind == "map" else old.start
            new = _flow_map(entry, styles)
        return text[:start] + new + text[_content_end(text, old) :]
    styles = _key_styles(sibling)
    if body.flow:
        new = f"{name}: {_flow_map(entry, styles)}"
        if not body.items:  # `{}` (after any anchor) -> `{name: {...}}`
            start = text.find("{", body.start)
            return text[: start + 1] + new + text[body.end - 1 :]
        at = _content_end(text, body.items[-1][1])
        return text[:at] + ", " + new + text[at:]
    last_key, last_value = body.items[-1]
    col = last_key.start - _line_start(text, last_key.start)
    at, lead = _after_line(text, _content_end(text, last_value), nl)
    inner = _block_indent(text, sibling) if sibling is not None else None
    if inner is not None and inner > col:  # block entries: one key a line, as the neighbour
        body_lines = [" " * inner + p for p in _pairs(entry, styles)]
        lines = [" " * col + f"{name}:", *body_lines]
    else:
        lines = [" " * col + f"{name}: {_flow_map(entry, styles)}"]
    return text[:at] + lead + nl.join(lines) + nl + text[at:]
