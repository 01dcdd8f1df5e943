"""evaluate@<experiment>: offline action error of a trained policy -> metrics and plots, on
the training variant's held-out episodes and every episode of each `eval_on` variant. Reads
`experiments.<experiment>.variant` and `.eval`."""

from __future__ import annotations

from pathlib import Path

from pipeline.stages.runner import Stage
from trainer.evaluate import EvalReport, evaluate
from trainer.stages.common import ExperimentStage, experiment_stage, refuse_existing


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
    refuse_existing(out, force)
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
        threads=exp.threads,
    )


EVALUATE_STAGE = Stage(
    "evaluate",
    "experiment",
    experiment_stage,
    evaluate_experiment,
    inputs=("model", "datasets"),
    outputs=("plots",),
)
