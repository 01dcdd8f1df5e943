"""The layer rule of docs/DESIGN.md ("Layers: who may import whom"), checked on the import graph
of `pipeline/` and `trainer/` as the code has it: no module imports a higher layer, no import
circle between modules, and the few libraries that one module owns stay there. Imports inside
functions count (the code imports lazily); `if TYPE_CHECKING:` blocks do not (they never run).
The graph is read with scripts/stage_deps.py's reader, the same one that writes dvc.yaml."""

from __future__ import annotations

import ast
from pathlib import Path

from scripts import stage_deps as deps
from tests.conftest import REPO

# Lowest first; a module may import its own layer and lower ones (DESIGN.md's table).
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", ("pipeline/__init__.py", "pipeline/errors.py", "pipeline/schema.py",
              "pipeline/interrupts.py", "pipeline/prompt.py", "pipeline/process.py")),
    ("config", ("pipeline/config/",)),
    ("store", ("pipeline/store/",)),
    ("sources, samples, features, exports", ("pipeline/sources/", "pipeline/samples/",
                                             "pipeline/features/", "pipeline/exports/")),
    ("execution", ("pipeline/execution/",)),
    ("stages", ("pipeline/stages/",)),
    ("front", ("pipeline/preview.py", "pipeline/view.py", "pipeline/cli/")),
    ("trainer", ("trainer/",)),
]  # fmt: skip
# Libraries one part of the code owns (DESIGN.md): nobody else imports them.
OWNERS = {
    "ray": ("pipeline/execution/ray_executor.py",),
    "h5py": ("pipeline/sources/", "pipeline/samples/", "pipeline/exports/"),
    "rosbags": ("pipeline/sources/", "pipeline/samples/"),
    "rerun": ("pipeline/view.py",),
}


def _layer(rel: str) -> int:
    for i, (_, prefixes) in enumerate(LAYERS):
        if any(rel == p or rel.startswith(p) for p in prefixes):
            return i
    raise AssertionError(f"{rel} is in no layer of DESIGN.md: add it to LAYERS and the table")


def _modules() -> list[Path]:
    return sorted(p for d in ("pipeline", "trainer") for p in (REPO / d).rglob("*.py"))


def _edges(path: Path) -> tuple[set[Path], set[str]]:
    """The repository modules `path` imports directly (`from pkg import sub` is an edge to
    `sub`, not to `pkg/__init__.py`), and the top-level third-party names it imports."""
    name, package = deps.module_name(path)
    here = name.split(".") if package else name.split(".")[:-1]
    found: set[Path] = set()
    outside: set[str] = set()

    def add(dotted: str) -> bool:
        file = deps.module_file(dotted, None)
        if file is not None:
            found.add(file)
            return True
        return False

    for node in deps._nodes(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if not add(alias.name):
                    outside.add(alias.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            parts = here[: len(here) - node.level + 1] if node.level else []
            base = ".".join([*parts, *([node.module] if node.module else [])])
            subs = [add(f"{base}.{a.name}") for a in node.names]
            if not all(subs) and not add(base):
                outside.add(base.split(".")[0])
    found.discard(path)
    return found, outside


def test_no_module_imports_a_higher_layer_and_owned_libraries_stay_owned() -> None:
    upward, foreign = [], []
    for path in _modules():
        rel = path.relative_to(REPO).as_posix()
        targets, outside = _edges(path)
        for t in targets:
            trel = t.relative_to(REPO).as_posix()
            if trel.startswith(("pipeline/", "trainer/")) and _layer(trel) > _layer(rel):
                upward.append(f"{rel} ({LAYERS[_layer(rel)][0]}) imports {trel} "
                              f"({LAYERS[_layer(trel)][0]})")  # fmt: skip
        for lib, owners in OWNERS.items():
            if lib in outside and not rel.startswith(owners):
                foreign.append(f"{rel} imports {lib}")
    assert not upward, "\n".join(upward)
    assert not foreign, "\n".join(foreign)


def test_no_import_circles() -> None:
    graph = {p: _edges(p)[0] for p in _modules()}
    index: dict[Path, int] = {}
    low: dict[Path, int] = {}
    stack: list[Path] = []
    circles: list[list[str]] = []

    def visit(v: Path) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w.relative_to(REPO).as_posix())
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    assert not circles, circles


def test_the_layer_table_names_every_module() -> None:
    for path in _modules():
        _layer(path.relative_to(REPO).as_posix())
