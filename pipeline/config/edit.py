"""Variants in params.yaml: adding one in place, and listing them with their stages' status.

`add_variant` changes only the lines it adds or replaces: the edit is a splice of the file's
text (`pipeline.config.splice`), never a YAML round trip, which would rewrite lines it did not
touch (`camera: null` as `camera:`). The edited text must read back as the old data with the
one variant set, and is validated as a whole by `pipeline.config.parse_params`, before it
replaces the file (atomically; through a symbolic link, the file it points to), so a bad name,
an unknown source or camera or an empty prompt leaves params.yaml as it was. Status comes from
DVC itself (`dvc status` of the variant's segment@ and assemble@ stages).
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pipeline.config.parse import (
    check_cameras,
    check_name,
    check_prompt,
    declared_cameras,
    load_params,
    parse_params,
)
from pipeline.config.splice import set_entry
from pipeline.config.yaml_file import load_yaml
from pipeline.errors import ConfigError, os_error_message

log = logging.getLogger(__name__)

# The cameras a source's import holds when params.yaml does not list them (the imported store,
# if built), or None when they cannot be known here; the command line supplies it.
CameraLookup = Callable[[str], list[str] | None]


def add_variant(
    params_file: Path,
    name: str,
    *,
    prompt: str,
    from_variant: str | None = None,
    source: str | None = None,
    cameras: list[str] | None = None,
    force: bool = False,
    source_cameras: CameraLookup | None = None,
) -> dict[str, Any]:
    """Add variant `name` (its source from `source`, else from `from_variant`) and return it.

    `cameras` given here must be cameras of the source: those its section lists, else those
    `source_cameras(source)` finds; when neither knows, a warning says segment@ checks them."""
    check_name(name, "variant")
    check_prompt(prompt, "--prompt")
    params = load_params(params_file)
    if name in params.variants and not force:
        raise ConfigError(
            f"{params_file}: variant {name!r} exists (prompt {params.variants[name].prompt!r}); "
            "pass --force to replace it"
        )
    given = cameras
    if source is None:
        if from_variant is None:
            raise ConfigError("say which source the variant shows: --from VARIANT or --source S")
        if from_variant not in params.variants:
            known = ", ".join(params.variants) or "none defined"
            raise ConfigError(f"--from {from_variant!r}: no such variant (variants: {known})")
        base = params.variants[from_variant]
        source = base.source
        cameras = cameras if cameras is not None else base.cameras
    if given is not None and source in params.sources:
        have = declared_cameras(params.sources[source])
        if have is None and source_cameras is not None:
            have = source_cameras(source)
        if have is None:
            log.warning(
                "--camera not checked: source %r lists no cameras and its import is not built "
                "yet; segment@%s checks them when it runs",
                source,
                name,
            )
        else:
            check_cameras(given, have, "--camera", source)
    entry: dict[str, Any] = {"source": source, "prompt": prompt}
    if cameras is not None:
        entry["cameras"] = list(cameras)
    _write_variant(params_file, name, entry)
    return entry


def _write_variant(params_file: Path, name: str, entry: dict[str, Any]) -> None:
    target = Path(os.path.realpath(params_file))  # a link stays a link; its file changes
    try:
        before = target.read_bytes()
        mode = target.stat().st_mode & 0o777
    except OSError as exc:
        raise ConfigError(f"cannot read the params file: {os_error_message(exc, target)}") from None
    old = load_yaml(params_file, before) or {}
    expected = {**old, "variants": {**(old.get("variants") or {}), name: entry}}
    try:
        after = set_entry(before.decode("utf-8"), "variants", name, entry).encode("utf-8")
        new = load_yaml(params_file, after)
    except (ValueError, yaml.YAMLError, ConfigError):
        new = None
    if new != expected:  # the splice reached beyond the entry: never written
        raise ConfigError(
            f"{params_file}: cannot add variants.{name} without changing other lines (its "
            f"variants section is laid out in a way this edit does not handle); add it by "
            f"hand under variants: `{name}: {json.dumps(entry)}`"
        )
    parse_params(new, str(params_file))  # the whole file, as stages will see it
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    except OSError as exc:
        raise ConfigError(
            f"cannot write the params file: {os_error_message(exc, target)}"
        ) from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(after)
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise ConfigError(
                f"cannot write the params file: {os_error_message(exc, target)}"
            ) from None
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
