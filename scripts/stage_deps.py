"""The code each DVC stage runs, computed from its imports: `dvc.yaml`'s code deps, never by hand.

    .venv/bin/python scripts/stage_deps.py --check   # exit 1, naming missing / extra paths
    .venv/bin/python scripts/stage_deps.py --write   # rewrite the code deps of every stage

DVC re-runs a stage when one of its `deps:` changes, so a stage must list every file of code
that decides its output; a hand-kept list drifted (no stage listed pipeline/storage.py, which
chooses the codec and so the stored bytes), leaving stale stores DVC called up to date. Here a
stage's code deps are the import closure of the script its `cmd` runs (`python stages/X.py`,
`python ../transfer.py`, `python -m package.module`), found by reading the source with `ast`:
nothing of the project is imported or run, so it is fast and needs no torch.

What counts as an import, followed transitively through the repository's own modules:
- `import a.b.c` and `from a.b import c` anywhere in a module, at module level or inside a
  function (the code imports lazily a lot); `c` counts when it is a submodule of `a.b`;
  relative imports resolve against the importing module's package;
- every package `__init__.py` on the way to an imported module (Python runs them all);
- a string constant that is exactly a dotted module name of the repository, as in
  `IMPORTERS = {"hdf5": "pipeline.sources.hdf5"}` for `importlib.import_module`;
- not the body of `if TYPE_CHECKING:`, which never runs.
Modules are found in the repository root, then `s2-zarr-codecs/` (the installed codec package,
whose source decides the encoded bytes), then the script's own folder; anything else (numpy,
torch, zarr) is a third-party import and is not a dep (its version is pinned elsewhere).

Code deps are written as file paths, one per module, relative to the dvc.yaml's folder (and the
stage's `wdir`), sorted, after the stage's other deps. Never a folder: DVC would hash everything
in it (`__pycache__/*.pyc` included) and a folder hides which of its modules a stage runs.

A dep counts as code, and `--write` replaces it, when it is a `.py` path or a folder (or a
missing path) under a top-level folder of the repository that holds Python files; every other
dep (`data/imported/${key}.zarr`, `${item.path}`, `${models.dir}/depth`, a data file) is kept,
in its order and with its comments (ruamel.yaml round trip). A stage whose `cmd` runs no
Python script is an error: this tool cannot tell what code it runs.

tests/test_stage_deps.py fails when a dvc.yaml's code deps differ from the computed ones, so
after moving or adding imports run `--write` and commit the dvc.yaml files with the code.
"""

from __future__ import annotations

import argparse
import ast
import functools
import os
import re
import shlex
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
DVC_FILES = ("dvc.yaml", "benchmarks/dvc/dvc.yaml")
# Where top-level modules are found, in order, relative to the repository; then the folder of
# the script a stage runs (`_roots`).
SEARCH_ROOTS = (".", "s2-zarr-codecs")
_DOTTED = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+")
_PYTHON = re.compile(r"python(3(\.\d+)?)?")


class StageDepsError(Exception):
    """A dvc.yaml this tool cannot read: one line naming the file, the stage and the fix."""


@dataclass(frozen=True)
class StageCode:
    """One stage (group) of a dvc.yaml: its deps node and the code deps it should list."""

    dvc_file: str  # repo-relative
    name: str  # the stage group's name
    base: Path  # the folder its paths are relative to: the dvc.yaml's, or its `wdir`
    deps: Any  # the ruamel sequence of the stage's deps (edited in place by --write)
    code: tuple[str, ...]  # the computed code deps, sorted, relative to the stage's folder

    def listed(self) -> list[str]:
        return [d for d in self.deps if isinstance(d, str) and is_code_dep(self.base, d)]

    def problems(self) -> list[str]:
        listed = self.listed()
        missing = sorted(set(self.code) - set(listed))
        extra = sorted(set(listed) - set(self.code))
        where = f"{self.dvc_file}: stages.{self.name}.deps"
        out = [f"{where}: missing {', '.join(missing)}"] if missing else []
        out += [f"{where}: extra {', '.join(extra)}"] if extra else []
        if not out and listed != list(self.code):
            out.append(f"{where}: code deps out of order (sorted, after the data deps)")
        return out


# --- the import closure ------------------------------------------------------------------------


def _roots(script_dir: Path | None) -> list[Path]:
    return [*(REPO / r for r in SEARCH_ROOTS), *([script_dir] if script_dir else [])]


def module_file(name: str, script_dir: Path | None) -> Path | None:
    """The file Python runs for module `name` (a package's `__init__.py`), if it is the
    repository's; None for a third-party module, an attribute or a namespace folder."""
    for root in _roots(script_dir):
        base = root.joinpath(*name.split("."))
        if (base / "__init__.py").is_file():
            return base / "__init__.py"
        if base.with_suffix(".py").is_file():
            return base.with_suffix(".py")
    return None


def _is_namespace(name: str, script_dir: Path) -> bool:
    """A folder without `__init__.py` (`stages`, `benchmarks`): a package with no code."""
    return any(root.joinpath(*name.split(".")).is_dir() for root in _roots(script_dir))


def module_name(path: Path) -> tuple[str, bool]:
    """A repository file's module name and whether it is a package (`__init__.py`)."""
    rel = path.relative_to(REPO)
    for root in SEARCH_ROOTS[1:]:
        if rel.is_relative_to(root):
            rel = rel.relative_to(root)
    parts = list(rel.with_suffix("").parts)
    package = parts[-1] == "__init__"
    return ".".join(parts[:-1] if package else parts), package


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _nodes(tree: ast.AST) -> Iterator[ast.AST]:
    """Every node of `tree`, in function bodies too, but not under `if TYPE_CHECKING:`."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            todo.extend(node.orelse)
        else:
            todo.extend(ast.iter_child_nodes(node))


@functools.cache
def imported_names(path: Path) -> tuple[frozenset[str], frozenset[str]]:
    """The dotted names a module imports (third-party ones included; `closure` drops them), and
    its string constants that look like dotted module names."""
    name, package = module_name(path)
    here = name.split(".") if package else name.split(".")[:-1]
    names: set[str] = set()
    strings: set[str] = set()
    for node in _nodes(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            parts = here[: len(here) - node.level + 1] if node.level else []
            base = ".".join([*parts, *([node.module] if node.module else [])])
            names.add(base)
            names.update(f"{base}.{a.name}".strip(".") for a in node.names if a.name != "*")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            strings.update(m.group() for m in [_DOTTED.fullmatch(node.value)] if m)
    names.discard("")
    return frozenset(names), frozenset(strings)


def closure(script: Path) -> set[Path]:
    """Every repository file that running `script` may import, `script` included."""
    seen = {script}
    todo = [script]
    while todo:
        names, strings = imported_names(todo.pop())
        # A string is an import only when it names a module of the repository itself, found in
        # the search roots: "depth.batch_size" is a params key, not stages/depth.py.
        names |= {s for s in strings if module_file(s, None) is not None}
        for name in names:
            parts = name.split(".")
            for i in range(1, len(parts) + 1):
                prefix = ".".join(parts[:i])
                file = module_file(prefix, script.parent)
                if file is None:
                    if _is_namespace(prefix, script.parent):
                        continue
                    break  # third-party, or an attribute (`from pipeline.config import X`)
                if file not in seen:
                    seen.add(file)
                    todo.append(file)
    return seen


# --- dvc.yaml --------------------------------------------------------------------------------


@functools.cache
def _code_roots() -> frozenset[str]:
    """Top-level folders of the repository that hold Python files."""
    skip = {".venv", "data", ".git", ".dvc"}
    return frozenset(
        p.name
        for p in REPO.iterdir()
        if p.is_dir()
        and p.name not in skip
        and not p.name.startswith(".venv")  # .venv-zarr2, .venv-robomimic (export_envs.sh)
        and next(p.rglob("*.py"), None) is not None
    )


def is_code_dep(base: Path, dep: str) -> bool:
    """Whether `dep` (relative to `base`) is code this tool owns rather than data to keep."""
    if "${" in dep:
        return False
    path = (base / dep).resolve()
    if not path.is_relative_to(REPO):
        return False
    rel = path.relative_to(REPO)
    if rel.suffix == ".py":
        return True
    return bool(rel.parts) and rel.parts[0] in _code_roots() and not path.is_file()


def stage_script(dvc_file: str, name: str, cmd: Any, base: Path) -> Path:
    """The Python file a stage's `cmd` runs: `python X.py ...` or `python -m pkg.mod ...`."""
    words = shlex.split(" ".join(cmd) if isinstance(cmd, list) else str(cmd))
    for i, word in enumerate(words[:-1]):
        if not _PYTHON.fullmatch(Path(word).name):
            continue
        nxt = words[i + 1]
        if nxt == "-m" and i + 2 < len(words):
            found = module_file(words[i + 2], base)
            if found is not None and found.name == "__init__.py":
                found = found.with_name("__main__.py")
            if found is not None and found.is_file():
                return found
        elif nxt.endswith(".py") and "${" not in nxt and (base / nxt).is_file():
            return (base / nxt).resolve()
    raise StageDepsError(
        f"{dvc_file}: stages.{name}.cmd: runs no Python script of the repository "
        f"(`python stages/X.py ...` or `python -m module`), so its code deps cannot be computed"
    )


def _yaml() -> Any:
    from ruamel.yaml import YAML

    y = YAML()  # round trip: comments, order and `>-` scalars kept
    y.indent(mapping=2, sequence=4, offset=2)
    y.width = 4096
    y.preserve_quotes = True
    return y


def stages_of(dvc_file: str, doc: Any) -> list[StageCode]:
    """Every stage group of a loaded dvc.yaml with the code deps it should list."""
    from ruamel.yaml.comments import CommentedSeq

    out = []
    for name, stage in (doc.get("stages") or {}).items():
        body = stage.get("do", stage)
        base = ((REPO / dvc_file).parent / str(body.get("wdir", "."))).resolve()
        script = stage_script(dvc_file, name, body.get("cmd", ""), base)
        code = sorted(Path(os.path.relpath(f, base)).as_posix() for f in closure(script))
        if body.get("deps") is None:
            body["deps"] = CommentedSeq()
        out.append(StageCode(dvc_file, name, base, body["deps"], tuple(code)))
    return out


def rewrite(stage: StageCode) -> None:
    """Replace the stage's code deps by the computed ones; the other deps keep their places."""
    for i in reversed(range(len(stage.deps))):
        dep = stage.deps[i]
        if isinstance(dep, str) and is_code_dep(stage.base, dep):
            del stage.deps[i]
    stage.deps.extend(stage.code)


def run(write: bool) -> list[str]:
    """Check (or rewrite) every dvc.yaml of `DVC_FILES`; the problems found, one per line."""
    y = _yaml()
    problems: list[str] = []
    for dvc_file in DVC_FILES:
        path = REPO / dvc_file
        doc = y.load(path.read_text())
        stages = stages_of(dvc_file, doc)
        found = [p for s in stages for p in s.problems()]
        problems += found
        if write and found:
            for stage in stages:
                rewrite(stage)
            with path.open("w") as f:
                y.dump(doc, f)
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="report differences (the default)")
    mode.add_argument("--write", action="store_true", help="rewrite the code deps")
    args = ap.parse_args(argv)
    try:
        problems = run(write=args.write)
    except StageDepsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in problems:
        print(line)
    if args.write:
        print("rewrote the code deps above" if problems else "up to date")
        return 0
    if problems:
        print("fix: .venv/bin/python scripts/stage_deps.py --write", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
