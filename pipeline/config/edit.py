"""Variants in params.yaml: adding one in place, and listing them with their stages' status.

`add_variant` edits params.yaml with ruamel.yaml's round trip, so comments, key order and the
flow style of the neighbouring entries survive; the edited text is validated as a whole by
`pipeline.config.parse_params` before it replaces the file (atomically), so a bad name, an
unknown source or an empty prompt leaves params.yaml as it was. Status comes from DVC itself
(`dvc status` of the variant's segment@ and assemble@ stages).
"""

from __future__ import annotations

import io
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.config import check_name, check_prompt, load_params, parse_params
from pipeline.errors import ConfigError


def _yaml() -> Any:
    from ruamel.yaml import YAML

    y = YAML()  # round trip: comments, order and styles are kept
    y.preserve_quotes = True
    y.width = 100
    return y


def add_variant(
    params_file: Path,
    name: str,
    *,
    prompt: str,
    from_variant: str | None = None,
    source: str | None = None,
    cameras: list[str] | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Add variant `name` (its source from `source`, else from `from_variant`) and return it."""
    check_name(name, "variant")
    check_prompt(prompt, "--prompt")
    params = load_params(params_file)
    if name in params.variants and not force:
        raise ConfigError(
            f"{params_file}: variant {name!r} exists (prompt {params.variants[name].prompt!r}); "
            "pass --force to replace it"
        )
    if source is None:
        if from_variant is None:
            raise ConfigError("say which source the variant shows: --from VARIANT or --source S")
        if from_variant not in params.variants:
            known = ", ".join(params.variants) or "none defined"
            raise ConfigError(f"--from {from_variant!r}: no such variant (variants: {known})")
        base = params.variants[from_variant]
        source = base.source
        cameras = cameras if cameras is not None else base.cameras
    entry: dict[str, Any] = {"source": source, "prompt": prompt}
    if cameras is not None:
        entry["cameras"] = list(cameras)
    _write_variant(params_file, name, entry)
    return entry


def _write_variant(params_file: Path, name: str, entry: dict[str, Any]) -> None:
    from ruamel.yaml.comments import CommentedMap, CommentedSeq

    y = _yaml()
    doc = y.load(params_file.read_text())
    variants = doc.get("variants")
    if variants is None:
        variants = doc["variants"] = CommentedMap()
    node = CommentedMap(entry)
    siblings = [v for v in variants.values() if isinstance(v, CommentedMap)]
    if not siblings or siblings[-1].fa.flow_style():  # match the entries around it
        node.fa.set_flow_style()
    if "cameras" in node:
        seq = CommentedSeq(node["cameras"])
        seq.fa.set_flow_style()
        node["cameras"] = seq
    variants[name] = node
    buf = io.StringIO()
    y.dump(doc, buf)
    text = buf.getvalue()
    import yaml

    parse_params(yaml.safe_load(text), str(params_file))  # the whole file, as stages will see it
    fd, tmp = tempfile.mkstemp(dir=params_file.parent, prefix=f".{params_file.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, params_file.stat().st_mode & 0o777)
        os.replace(tmp, params_file)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass(frozen=True)
class VariantStatus:
    name: str
    source: str
    prompt: str
    cameras: list[str] | None
    status: str  # "up to date", "changed: segment@x, ...", or why it is unknown


def list_variants(params_file: Path, *, with_status: bool = True) -> list[VariantStatus]:
    """Every variant of params.yaml; with DVC's view of its stages when in a DVC repository."""
    params = load_params(params_file)
    changed: set[str] | None = None
    why = "unknown (not in a DVC repository)"
    if with_status:
        changed, why = _changed_stages(params_file.resolve().parent)
    out = []
    for name, v in params.variants.items():
        stages = [f"segment@{name}", f"assemble@{name}"]
        if changed is None:
            status = why
        else:
            stale = [s for s in stages if s in changed]
            status = "changed: " + ", ".join(stale) if stale else "up to date"
        out.append(VariantStatus(name, v.source, v.prompt, v.cameras, status))
    return out


def _changed_stages(root: Path) -> tuple[set[str] | None, str]:
    if not (root / ".dvc").is_dir():
        return None, "unknown (not in a DVC repository)"
    try:
        from dvc.repo import Repo

        with Repo(str(root)) as repo:
            return set(repo.status()), ""
    except Exception as exc:  # dvc raises many kinds; status is informative only
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return None, f"unknown (dvc status: {first[:120]})"
