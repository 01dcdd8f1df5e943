"""export@<name>: a variant's dataset in another trainer's layout, as `s2 export` writes it.

The section (`exports.<name>`: `variant`, `to`, `rgb`, `fps`) says which dataset and which
format; the output is data/exports/<name> whatever the format (diffusion_policy and robomimic
open a path by its content, not its suffix). The one input DVC tracks is the dataset: the
imported store that holds its RGB frames is pinned by the dataset's record of it
(`check_input`), so a new import reaches an export through its rebuilt dataset.
"""

from __future__ import annotations

from pathlib import Path

from pipeline import config
from pipeline.config import ExportConfig
from pipeline.exports import export
from pipeline.exports.common import ExportReport
from pipeline.stages.runner import Stage


def build_export(
    cfg: ExportConfig, dataset: Path, out: Path, *, force: bool = False, progress: bool = False
) -> ExportReport:
    """Write `dataset` (variant `cfg.variant`'s) to `out` in `cfg.to`'s layout."""
    report: ExportReport = export(
        cfg.to, dataset, out, force=force, rgb=cfg.rgb, fps=cfg.fps, progress=progress
    )
    return report


STAGE = Stage("export", "export", config.export_stage, build_export, inputs=("dataset",))
