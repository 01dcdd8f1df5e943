"""Exports: an assembled dataset in the layouts other trainers read (docs/formats.md).

One library function per format, each with the stage contract (`claim_output`: checked,
locked, written to a partial sibling and renamed into place; refusals one line), called by
`s2 export` and by the `export@<name>` stage alike. Formats are named here once; each module is
imported only when its format is asked for (h5py, or LeRobot's writers, load only then).
"""

from __future__ import annotations

import importlib
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.config import ExportFormat
from pipeline.errors import ConfigError

# format -> (module, function): the function takes (dataset, out, *, force, ...).
FORMATS: dict[str, tuple[str, str]] = {
    "diffusion-policy": ("pipeline.exports.diffusion_policy", "export_diffusion_policy"),
    "robomimic": ("pipeline.exports.robomimic", "export_robomimic"),
    "lerobot": ("pipeline.exports.lerobot", "export_lerobot"),
}
assert list(FORMATS) == list(typing.get_args(ExportFormat)), "the formats are named twice"


def exporter(fmt: str) -> Callable[..., Any]:
    """The export function of `fmt`, imported now."""
    if fmt not in FORMATS:
        raise ConfigError(f"--to {fmt}: unknown format (known: {', '.join(FORMATS)})")
    module, name = FORMATS[fmt]
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:
            raise
        raise ConfigError(f"--to {fmt}: not in this build of s2-pipeline") from None
    return getattr(mod, name)


def export(
    fmt: str,
    dataset: str | Path,
    out: str | Path,
    *,
    force: bool = False,
    rgb: bool = True,
    fps: float | None = None,
    progress: bool = False,
) -> Any:
    """Export `dataset` to `out` in format `fmt` (see FORMATS). `fps` (LeRobot only): the
    frame rate where the source records none."""
    fn = exporter(fmt)
    if fmt == "lerobot":  # videos need RGB, and a rate
        if not rgb:
            raise ConfigError("--to lerobot: --no-rgb (rgb: false) is not taken by this format")
        return fn(dataset, out, force=force, fps=fps, progress=progress)
    if fps is not None:
        raise ConfigError(f"--to {fmt}: --fps (an export's fps) is taken by lerobot only")
    return fn(dataset, out, force=force, rgb=rgb)
