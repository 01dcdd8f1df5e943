"""The trainer's DVC stages, train@<experiment> and evaluate@<experiment>, as `Stage` specs for
`pipeline.stages.runner.main`, with the shape of every stage: NAME's section, then
`build(section, *inputs, out, *, force, progress, **outputs) -> report`.

train@NAME reads the training keys of `experiments.NAME` and the variant's dataset; for `[rgb]`
the dataset stands for the imported store it was built from, whose camera is read.
evaluate@NAME reads the evaluation keys, the checkpoint and the datasets folder, in which it
takes the training variant's dataset (held-out episodes) and each `eval_on` variant's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline import config
from pipeline.config import ExperimentConfig
from pipeline.errors import ConfigError
from pipeline.stages.runner import Stage
from trainer.checkpoint import FILENAME
from trainer.evaluate import EvalReport, evaluate
from trainer.train import TrainReport, train


@dataclass(frozen=True)
class ExperimentStage:
    """An experiment's validated section, with its name (metrics and messages carry it)."""

    name: str
    experiment: ExperimentConfig


def experiment_stage(params: config.Params, name: str) -> ExperimentStage:
    return ExperimentStage(name, config.experiment(params, name))


def _refuse_existing(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise ConfigError(f"{path}: already exists; pass --force (force=True) to replace it")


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

    _refuse_existing(out / FILENAME, force)
    data = load_experiment(cfg.experiment, dataset=dataset, progress=progress, name=cfg.name)
    return train(
        cfg.experiment, data, out, name=cfg.name, metrics=metrics, plot=plot, progress=progress
    )


def evaluate_experiment(
    cfg: ExperimentStage,
    model: Path,
    datasets: Path,
    out: Path,
    *,
    plots: Path | None = None,
    force: bool = False,
    progress: bool = False,
) -> EvalReport:
    """Evaluate experiment `cfg.name`'s checkpoint in `model` on the datasets in `datasets`
    (its variant's held-out episodes, every episode of each `eval_on` variant) -> `out` JSON."""
    _refuse_existing(out, force)
    exp = cfg.experiment
    variants = dict.fromkeys([exp.variant, *exp.eval_on])
    return evaluate(
        model,
        {v: datasets / f"{v}.zarr" for v in variants},
        inference_steps=exp.inference_steps,
        max_windows=exp.eval_windows,
        out=out,
        plots=plots,
        progress=progress,
        device=exp.device,
    )


TRAIN_STAGE = Stage(
    "train",
    "experiment",
    experiment_stage,
    train_experiment,
    inputs=("dataset",),
    outputs=("metrics", "plot"),
)
EVALUATE_STAGE = Stage(
    "evaluate",
    "experiment",
    experiment_stage,
    evaluate_experiment,
    inputs=("model", "datasets"),
    outputs=("plots",),
)
