"""train@<experiment>: an S²-Diffusion policy (or a baseline) on its variant's dataset ->
models/<experiment>/. Reads `experiments.<experiment>.variant` and `.train` (what
`pipeline.config.experiment_keys("train")` names); for `[rgb]` the
dataset stands for the imported store it was built from, whose camera is read."""

from __future__ import annotations

from pathlib import Path

from pipeline.stages.runner import Stage
from trainer.checkpoint import FILENAME
from trainer.stages.common import ExperimentStage, experiment_stage, refuse_existing
from trainer.train import TrainReport, train


def train_experiment(
    cfg: ExperimentStage,
    dataset: Path,
    out: Path,
    *,
    metrics: Path | None = None,
    plot: Path | None = None,
    force: bool = False,
    progress: bool = False,
) -> TrainReport:
    """Train experiment `cfg.name` on its variant's dataset; the checkpoint goes into `out`."""
    from trainer.data import load_experiment

    refuse_existing(out / FILENAME, force)
    data = load_experiment(cfg.experiment, dataset=dataset, progress=progress, name=cfg.name)
    return train(
        cfg.experiment, data, out, name=cfg.name, metrics=metrics, plot=plot, progress=progress
    )


TRAIN_STAGE = Stage(
    "train",
    "experiment",
    experiment_stage,
    train_experiment,
    inputs=("dataset",),
    outputs=("metrics", "plot"),
)
