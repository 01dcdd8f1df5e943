"""The derived stages: depth@<source>, segment@<variant>, assemble@<variant>.

Each has the shape of the importers (`pipeline.sources`): a library function taking its config
section (`pipeline.config.DepthStage`, ...), its input stores and an output path, returning a
`StageReport`; the `s2` command and the DVC stage script call that same function. The model
stages describe their work as picklable tasks over episodes (`tasks.py`, no Ray) and hand them
to an executor: `pipeline.distributed.RayExecutor` in the pipeline, `LocalExecutor` in tests
and wherever Ray is not wanted. The driver alone writes the output, episode by episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class StageReport:
    """What a stage did, for its one-line summary and the store's attributes."""

    stage: str
    out: Path
    episodes: int = 0
    frames: int = 0
    counts: dict[str, int] = field(default_factory=dict)  # e.g. "frames without detection"
    smoke: bool = False

    def summary(self) -> str:
        extra = "".join(f", {v} {k}" for k, v in self.counts.items())
        smoke = " (SMOKE MODELS: not meaningful)" if self.smoke else ""
        return f"{self.episodes} episodes, {self.frames} frames{extra}{smoke}"
