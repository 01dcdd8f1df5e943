"""What train@ and evaluate@ share: an experiment's section with its name, and the rule that
an existing output is replaced only with `force`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline import config
from pipeline.config import ExperimentConfig
from pipeline.errors import ConfigError


@dataclass(frozen=True)
class ExperimentStage:
    """An experiment's validated section, with its name (metrics and messages carry it)."""

    name: str
    experiment: ExperimentConfig


def experiment_stage(params: config.Params, name: str) -> ExperimentStage:
    return ExperimentStage(name, config.experiment(params, name))


def refuse_existing(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise ConfigError(f"{path}: already exists; pass --force (force=True) to replace it")
