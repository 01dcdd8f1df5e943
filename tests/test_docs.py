"""Every command that README.md, docs/*.md and benchmarks/README.md show runs as written.

Checked cheaply: nothing is run. The docs are the first thing a user copies from, and they drift
as options change; this keeps each command honest against the real parser and the real files.

The rule for what is a command:

- A fenced block tagged ```bash, ```sh or untagged holds commands, one a line; a line ending in
  `\\` continues on the next; `# ...` comments are dropped; `&&` separates commands; leading
  `VAR=value` assignments are skipped. A ```console block is a session: its commands are the
  lines starting with `$ `, the other lines are output. Any other tag (```text for output or
  messages, ```yaml, ```python) is not checked.
- A command line with a `[` in it is a synopsis (`s2 inspect STORE [--json] [--verify]`); one
  without is an example. Placeholders (`SRC.hdf5`, `PATH...`, `fail|keep`) are plain words.

What is checked, by the command's first word:

- `s2`: the real parser of `pipeline.cli` (`build_parser()`). An example must pass
  `parse_args` whole. A synopsis must name a command (its first words) and every `--flag` in it,
  bracketed or not, must be an option of that command.
- `scripts/X`: the file exists. `python X.py` / `.venv/bin/python X.py`: the file exists, and
  each `--flag` given to a script of `benchmarks/` is defined in its source.
  `python -m pytest PATH...`: the paths exist.
- `pip install` / `.venv/bin/pip install`: files named by `-c`, `-e` or a `./` path exist, and
  every `package==version` on the line (comments included) is the version the project pins.
- `dvc`, `git`, `ray`, `cd`, `source`: not checked (their own tools' options).

Also: a shell block holding an output line (`$ ...` or `s2: ...`) must be tagged `console` or
`text`; no command sits in an indented (unchecked) code block; every relative link points to a
file that exists and, with `#anchor`, to one of its headings.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.cli import build_parser
from tests.conftest import REPO

DOCS = sorted([REPO / "README.md", REPO / "benchmarks" / "README.md", *REPO.glob("docs/*.md")])
SHELL_TAGS = {"bash", "sh", "shell", ""}
PREFIXES = ("s2 ", "dvc ", "scripts/", "python", ".venv/bin/", "pip ")
FENCE = re.compile(r"^(\s*)```\s*([\w-]*)\s*$")
FLAG = re.compile(r"(?<![\w-])--[a-z][\w-]*")
PIN = re.compile(r"([A-Za-z0-9][A-Za-z0-9_.-]*)(?:\[[\w,]+\])?==([\w.+-]+)")


def _rel(path: Path) -> str:
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


@dataclass(frozen=True)
class Command:
    doc: Path
    line: int  # 1-based line of the command's first line in the doc
    text: str  # as written, continuation lines joined
    argv: tuple[str, ...]

    @property
    def where(self) -> str:
        return f"{_rel(self.doc)}:{self.line}"

    @property
    def synopsis(self) -> bool:
        return "[" in self.text


@dataclass(frozen=True)
class Block:
    doc: Path
    tag: str
    first_line: int  # 1-based line of the first line inside the fence
    lines: tuple[str, ...]


def blocks(doc: Path) -> list[Block]:
    """The fenced blocks of a Markdown file, each with its lines de-indented by its fence's."""
    out: list[Block] = []
    lines = doc.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, tag = len(m.group(1)), m.group(2).lower()
        body: list[str] = []
        j = i + 1
        while j < len(lines) and lines[j].strip() != "```":
            body.append(lines[j][indent:] if lines[j][:indent].isspace() else lines[j])
            j += 1
        assert j < len(lines), f"{_rel(doc)}:{i + 1}: fence never closed"
        out.append(Block(doc, tag, i + 2, tuple(body)))
        i = j + 1
    return out


def logical_lines(block: Block) -> list[tuple[int, str]]:
    """(line number, text) of each command line of a block, `\\` continuations joined."""
    out: list[tuple[int, str]] = []
    pending: tuple[int, str] | None = None
    for k, raw in enumerate(block.lines):
        number = block.first_line + k
        if pending is None:
            if block.tag == "console":
                if not raw.startswith("$ "):
                    continue
                raw = raw[2:]
            pending = (number, "")
        text = pending[1] + raw.rstrip()
        if text.endswith("\\"):
            pending = (pending[0], text[:-1] + " ")
            continue
        if text.strip():
            out.append((pending[0], text.strip()))
        pending = None
    return out


def commands(doc: Path) -> list[Command]:
    out: list[Command] = []
    for block in blocks(doc):
        if block.tag not in SHELL_TAGS and block.tag != "console":
            continue
        for number, text in logical_lines(block):
            words = shlex.split(text, comments=True)
            part: list[str] = []
            for word in [*words, "&&"]:
                if word not in ("&&", ";", "||"):
                    part.append(word)
                    continue
                while part and re.match(r"^[A-Za-z_]\w*=", part[0]):
                    part.pop(0)  # VAR=value before a command
                if part:
                    out.append(Command(doc, number, text, tuple(part)))
                part = []
    return out


ALL = [c for doc in DOCS for c in commands(doc)]
S2 = [c for c in ALL if c.argv[0] == "s2"]


def _leaf(argv: tuple[str, ...]) -> tuple[argparse.ArgumentParser, list[str]]:
    """The parser of the command that argv names (walking subcommands), and its words."""
    parser = build_parser()
    path: list[str] = []
    rest = list(argv)
    while True:
        while rest and rest[0] == "--debug" and not path:
            rest.pop(0)
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            return parser, path
        if not rest or rest[0] not in subs[0].choices:
            raise AssertionError(f"'s2 {' '.join(path)}' needs one of {sorted(subs[0].choices)}")
        path.append(rest.pop(0))
        parser = subs[0].choices[path[-1]]


def _flags(words: tuple[str, ...]) -> set[str]:
    return {f for w in words for f in FLAG.findall(w)}


def check_s2(cmd: Command) -> None:
    if cmd.synopsis:
        parser, path = _leaf(cmd.argv[1:])
        known = {s for a in parser._actions for s in a.option_strings} | {"--debug"}
        unknown = sorted(_flags(cmd.argv[1:]) - known)
        assert not unknown, f"{cmd.where}: 's2 {' '.join(path)}' has no option {unknown}"
        return
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            build_parser().parse_args(list(cmd.argv[1:]))
    except SystemExit as exc:
        raise AssertionError(f"{cmd.where}: {cmd.text}\n{err.getvalue()}") from exc


@pytest.mark.parametrize("cmd", S2, ids=[c.where for c in S2])
def test_s2_command_parses(cmd: Command) -> None:
    check_s2(cmd)


def _pins() -> dict[str, str]:
    pins: dict[str, str] = {}
    for f in ("constraints.txt", "pyproject.toml", "s2-zarr-codecs/pyproject.toml"):
        for name, version in PIN.findall((REPO / f).read_text(encoding="utf-8")):
            pins[name.lower()] = version
    return pins


def _check_python(cmd: Command, args: list[str]) -> None:
    words = [w for w in args if not w.startswith("[") and not w.startswith("-")]
    if args[:2] == ["-m", "pytest"]:
        for w in args[2:]:
            if not w.startswith("-"):
                assert (REPO / w.split("::")[0]).exists(), f"{cmd.where}: no {w}"
        return
    if args[:1] == ["-m"] or not words:
        return  # python -m venv ...: not ours
    script = REPO / words[0]
    assert script.is_file(), f"{cmd.where}: no {words[0]}"
    if script.parent.name == "benchmarks":
        source = script.read_text(encoding="utf-8")
        missing = sorted(f for f in _flags(tuple(args)) if f'"{f}"' not in source)
        assert not missing, f"{cmd.where}: {words[0]} defines no option {missing}"


def _check_pip(cmd: Command, args: list[str]) -> None:
    pins = _pins()
    for name, version in PIN.findall(cmd.text):
        want = pins.get(name.lower())
        assert want == version, f"{cmd.where}: {name}=={version}, the project pins {want}"
    for k, w in enumerate(args):
        named = k > 0 and args[k - 1] in ("-c", "-e", "-r")
        if named or w.startswith("./"):
            path = re.sub(r"\[[\w,]+\]$", "", w)
            assert (REPO / path).exists(), f"{cmd.where}: no {w}"


def check_other(cmd: Command) -> None:
    head, args = cmd.argv[0], list(cmd.argv[1:])
    if head.startswith("scripts/"):
        assert (REPO / head).is_file(), f"{cmd.where}: no {head}"
    elif re.fullmatch(r"(\.venv/bin/)?python[\d.]*", head):
        _check_python(cmd, args)
    elif re.fullmatch(r"(\.venv/bin/)?pip[\d.]*", head) and args[:1] == ["install"]:
        _check_pip(cmd, args)


OTHER = [c for c in ALL if c.argv[0] not in ("s2", "dvc")]


@pytest.mark.parametrize("cmd", OTHER, ids=[c.where for c in OTHER])
def test_other_command_names_real_files(cmd: Command) -> None:
    check_other(cmd)


def test_the_docs_show_commands() -> None:
    """The extraction itself works: the docs hold many s2 commands, examples and synopses."""
    assert len(S2) >= 25 and sum(not c.synopsis for c in S2) >= 12
    in_readme = {c.argv[0] for c in ALL if c.doc.name == "README.md" and c.doc.parent == REPO}
    assert {"s2", "dvc", "scripts/demo.sh", "scripts/test.sh"} <= in_readme
    benchmarks = {c.argv[1] for c in ALL if c.argv[0] == ".venv/bin/python" and len(c.argv) > 1}
    shown = {f"benchmarks/{p.name}" for p in (REPO / "benchmarks").glob("*.py")}
    assert shown <= benchmarks, f"benchmarks without a command: {sorted(shown - benchmarks)}"


def test_the_checks_catch_mistakes(tmp_path: Path) -> None:
    """Each check fails on the mistake it is for (a test that cannot fail checks nothing)."""
    doc = tmp_path / "bad.md"
    doc.write_text(
        "```bash\n"
        "s2 inspect STORE [--jsno]\n"  # a synopsis with an option the command lacks
        "s2 import hdf5 only_src.hdf5  # no OUT\n"  # an example that does not parse
        "s2 import csv A B [--force]\n"  # a command that does not exist
        ".venv/bin/python benchmarks/storage.py --fast\n"  # an option the benchmark lacks
        "scripts/nope.sh\n"
        "pip install zarr==0.0.1\n"  # not the pinned version
        "```\n"
        "```console\n$ s2 variant list --jsn\noutput\n```\n",
        encoding="utf-8",
    )
    found = commands(doc)
    assert [c.argv[0] for c in found] == ["s2"] * 3 + [
        ".venv/bin/python",
        "scripts/nope.sh",
        "pip",
        "s2",
    ]
    for cmd in found:
        with pytest.raises(AssertionError):
            (check_s2 if cmd.argv[0] == "s2" else check_other)(cmd)


@pytest.mark.parametrize("doc", DOCS, ids=[str(d.relative_to(REPO)) for d in DOCS])
def test_commands_are_in_checked_blocks(doc: Path) -> None:
    """Output is tagged as output, and no command hides in an indented code block."""
    for block in blocks(doc):
        if block.tag in SHELL_TAGS:
            for k, line in enumerate(block.lines):
                assert not line.startswith(("$ ", "s2: ")), (
                    f"{doc.relative_to(REPO)}:{block.first_line + k}: output in a shell block; "
                    "tag it console or text"
                )
    inside = False
    for number, line in enumerate(doc.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE.match(line) or (inside and line.strip() == "```"):
            inside = not inside
        elif not inside and re.match(r"^ {4,}", line):
            assert not line.strip().startswith((*PREFIXES, "$ ")), (
                f"{doc.relative_to(REPO)}:{number}: a command in an indented block; fence it"
            )


def _slug(heading: str) -> str:
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(doc: Path) -> set[str]:
    seen: dict[str, int] = {}
    inside = False
    for line in doc.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line) or (inside and line.strip() == "```"):
            inside = not inside
        elif not inside and (m := re.match(r"^#{1,6} (.+)$", line)):
            slug = _slug(m.group(1))
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            if n:
                seen[f"{slug}-{n}"] = 1
    return set(seen)


@pytest.mark.parametrize("doc", DOCS, ids=[str(d.relative_to(REPO)) for d in DOCS])
def test_links_resolve(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"^[a-z]+:", target):
            continue  # https:, mailto:
        path, _, anchor = target.partition("#")
        file = (doc.parent / path).resolve() if path else doc
        assert file.exists(), f"{doc.relative_to(REPO)}: link to missing {target}"
        if anchor:
            assert anchor in _anchors(file), f"{doc.relative_to(REPO)}: no heading #{anchor}"
