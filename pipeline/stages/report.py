"""What every stage returns: a report with a one-line `summary()` (`Report`), and the one the
feature stages share (`StageReport`). The importers' and the trainer's reports satisfy the
same protocol, so the runner prints any stage's line the same way."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol


class Report(Protocol):
    """A stage's outcome: `summary()` is the line the stage script and `s2` print."""

    def summary(self) -> str: ...


@dataclass
class StageReport:
    """What a stage did, for its one-line summary and the store's attributes."""

    stage: str
    out: Path
    episodes: int = 0
    frames: int = 0
    counts: dict[str, int] = field(default_factory=dict)  # e.g. "frames without detection"
    smoke: bool = False
    cached: int | None = None  # episodes copied from the feature cache (None: not used)

    @property
    def computed(self) -> int:
        """Episodes the models computed in this run."""
        return self.episodes - (self.cached or 0)

    def summary(self) -> str:
        extra = "".join(f", {v} {k}" for k, v in self.counts.items())
        smoke = " (SMOKE MODELS: not meaningful)" if self.smoke else ""
        cache = ""
        if self.cached is not None:
            cache = f" ({self.computed} computed, {self.cached} from the feature cache)"
        return f"{self.episodes} episodes, {self.frames} frames{cache}{extra}{smoke}"
