"""The trainer's DVC stages, train@<experiment> and evaluate@<experiment>, as `Stage` specs for
`pipeline.run_stage.main` (which may not import the trainer, so they are defined here).

train@NAME reads `experiments.NAME.variant` and `.train` (what
`pipeline.config.experiment_keys("train")` names) and the variant's dataset; for `[rgb]` the
dataset stands for the imported store it was built from, whose camera is read. evaluate@NAME
reads `.variant` and `.eval`, the checkpoint and the datasets folder, in which it takes the
training variant's dataset (held-out episodes) and each `eval_on` variant's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline import config
from pipeline.run_stage import Stage


def _train(params: config.Params, name: str, paths: dict[str, Path], out: Path) -> Any:
    from trainer.data import load_experiment
    from trainer.train import train

    cfg = config.experiment(params, name)
    data = load_experiment(cfg, dataset=paths["dataset"], progress=True, name=name)
    return train(
        cfg, data, out, name=name, metrics=paths["metrics"], plot=paths["plot"], progress=True
    )


def _evaluate(params: config.Params, name: str, paths: dict[str, Path], out: Path) -> Any:
    from trainer.evaluate import evaluate

    cfg = config.experiment(params, name)
    variants = dict.fromkeys([cfg.variant, *cfg.eval_on])
    datasets = {v: paths["datasets"] / f"{v}.zarr" for v in variants}
    return evaluate(
        paths["model"],
        datasets,
        inference_steps=cfg.inference_steps,
        max_windows=cfg.eval_windows,
        out=out,
        plots=paths["plots"],
        progress=True,
        device=cfg.device,
    )


TRAIN_STAGE = Stage("experiment", ("dataset",), _train, label="train", outputs=("metrics", "plot"))
EVALUATE_STAGE = Stage(
    "experiment", ("model", "datasets"), _evaluate, label="evaluate", outputs=("plots",)
)
