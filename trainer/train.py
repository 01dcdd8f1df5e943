"""train@<experiment>: the S²-Diffusion recipe on an experiment's windows -> a checkpoint.

AdamW (lr from params, 1e-4 by default; diffusion_policy's betas and weight decay), a linear
warm-up of `warmup_steps` then cosine decay to zero at `steps`, and EMA weights (diffusers'
`EMAModel` with the power-0.75 warm-up diffusion_policy uses), which evaluation and deployment
use. Every step's batch, noise, diffusion steps and crops come from generators seeded by
(seed, step) alone, so a run is deterministic on CPU and a resumed run continues exactly as
an uninterrupted one would have. The checkpoint (`trainer.checkpoint`) is written atomically
every `SAVE_EVERY` steps and at the end; the loss log becomes a CSV DVC plots, and a metrics
JSON sums the run up.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from diffusers.training_utils import EMAModel
from tqdm import tqdm

from pipeline.config import ExperimentConfig, check_experiment, to_dict
from pipeline.config.experiments import WHERE
from pipeline.errors import ConfigError
from pipeline.execution.threads import governed
from pipeline.features.models.loading import resolve_device
from trainer.checkpoint import FILENAME, CheckpointError, load_checkpoint, save_checkpoint
from trainer.data import ExperimentData
from trainer.model import ModelSpec, PolicyNet, diffusion_loss, make_scheduler
from trainer.windows import Batch, WindowSet

log = logging.getLogger(__name__)

BETAS = (0.95, 0.999)  # diffusion_policy's AdamW
WEIGHT_DECAY = 1e-6
EMA_DECAY, EMA_POWER = 0.9999, 0.75  # diffusion_policy's: decay 1 - (1 + step)^-0.75, capped
SAVE_EVERY = 1000
LOG_POINTS = 50  # rows in the loss log over a run
VAL_WINDOWS = 64  # held-out windows the validation loss is measured on


@dataclass
class TrainReport:
    experiment: str
    out: Path
    steps: int
    seconds: float
    log: list[dict[str, float]] = field(default_factory=list)

    def summary(self) -> str:
        first, last = self.log[0]["loss"], self.log[-1]["loss"]
        return f"{self.steps} steps in {self.seconds:.0f} s, loss {first:.4f} -> {last:.4f}"


def model_spec(cfg: ExperimentConfig, record: dict[str, Any], name: str = "") -> ModelSpec:
    """The network's shapes; refuses keypoints on a 1x1 feature map, where every keypoint is
    the map's centre whatever the image shows (the policy would be blind)."""
    c, h, w = record["image_shape"]
    spec = ModelSpec(
        in_channels=c,
        image_hw=(h, w),
        lowdim_dim=record["lowdim_dim"],
        action_dim=record["action_dim"],
        horizon=cfg.horizon,
        n_obs_steps=cfg.n_obs_steps,
        down_dims=tuple(cfg.down_dims),
        kernel_size=cfg.kernel_size,
        n_groups=cfg.n_groups,
        step_embed_dim=cfg.step_embed_dim,
        crop=cfg.crop,
        pool=cfg.pool,
        resnet_widths=tuple(cfg.resnet_widths),
    )
    if spec.pool == "keypoints" and min(spec.feature_hw) < 2:
        ch, cw = spec.crop_hw
        raise ConfigError(
            f"experiments.{name or '<name>'}.train: images of {h}x{w} cropped to {ch}x{cw} give "
            f"the ResNet a {spec.feature_hw[0]}x{spec.feature_hw[1]} feature map, on which "
            "spatial-softmax keypoints carry no information: set image_size so that the crop "
            "is at least 33 pixels a side for ResNet-18 (image_size [40, 40] at crop 0.9), "
            "fewer resnet_widths, or pool: avg"
        )
    return spec


def step_seed(seed: int, step: int) -> int:
    """The seed of one step's randomness: a function of (seed, step) only."""
    return int(np.random.SeedSequence([seed, step]).generate_state(1)[0])


def make_ema(net: PolicyNet) -> EMAModel:
    return EMAModel(
        net.parameters(),
        decay=EMA_DECAY,
        use_ema_warmup=True,
        inv_gamma=1.0,
        power=EMA_POWER,
        foreach=True,
    )


class Trainer:
    """The network, optimiser, schedule and EMA of one experiment; `run` does the steps."""

    def __init__(self, cfg: ExperimentConfig, data: ExperimentData, name: str) -> None:
        self.cfg, self.data, self.name = cfg, data, name
        self.record = data.record(cfg)
        self.device = torch.device(resolve_device(cfg.device))
        torch.manual_seed(cfg.seed)  # the initial weights
        self.spec = model_spec(cfg, self.record, name)
        self.net = PolicyNet(self.spec).to(self.device)
        self.opt = torch.optim.AdamW(
            self.net.parameters(), lr=cfg.lr, betas=BETAS, weight_decay=WEIGHT_DECAY, fused=True
        )  # fused: one kernel over all parameters, 7x faster than the loop on CPU
        self.lr = get_cosine_schedule_with_warmup(self.opt, cfg.warmup_steps, cfg.steps)
        self.ema = make_ema(self.net)
        self.scheduler = make_scheduler()
        self.step = 0
        self.log: list[dict[str, float]] = []

    def state(self) -> dict[str, Any]:
        return {
            "experiment": self.name,
            "config": to_dict(self.cfg),
            "spec": self.spec.to_dict(),
            "data": self.record,
            "normalizer": self.data.normalizer.state(),
            "model": self.net.state_dict(),
            "ema": self.ema.state_dict(),
            "optimizer": self.opt.state_dict(),
            "lr_scheduler": self.lr.state_dict(),
            "step": self.step,
            "log": self.log,
        }

    def resume(self, path: Path) -> None:
        state = load_checkpoint(path)
        mine = {k: v for k, v in to_dict(self.cfg).items() if k not in WHERE}
        theirs = {k: v for k, v in state["config"].items() if k not in WHERE}
        if mine != theirs or state["data"]["split"] != self.record["split"]:
            diff = sorted(k for k in mine if mine[k] != theirs.get(k)) or ["data split"]
            raise CheckpointError(
                f"{path}: trained with other settings ({', '.join(diff)}); a run resumes only "
                "with the config and data it started with"
            )
        self.net.load_state_dict(state["model"])
        self.opt.load_state_dict(state["optimizer"])
        self.lr.load_state_dict(state["lr_scheduler"])
        self.ema.load_state_dict(state["ema"])
        self.ema.to(self.device)
        self.step, self.log = int(state["step"]), list(state["log"])

    def loss(self, batch: Batch, generator: torch.Generator) -> torch.Tensor:
        d = self.device
        return diffusion_loss(
            self.net,
            self.scheduler,
            batch.images.to(d),
            batch.lowdim.to(d),
            batch.action.to(d),
            generator,
        )

    def val_loss(self, held: WindowSet) -> float:
        """The loss on fixed held-out windows with fixed noise, centre crops (eval mode)."""
        rows = np.unique(np.linspace(0, len(held) - 1, min(len(held), VAL_WINDOWS)).astype(int))
        self.net.eval()
        with torch.no_grad():
            loss = self.loss(held.batch(rows), torch.Generator().manual_seed(self.cfg.seed))
        self.net.train()
        return float(loss)

    def run(self, out: Path, *, until: int | None = None, progress: bool = False) -> None:
        """Train from the current step to `steps` (or `until`), saving to `out`/checkpoint.pt."""
        cfg = self.cfg
        stop = min(cfg.steps, until if until is not None else cfg.steps)
        every = max(1, cfg.steps // LOG_POINTS)
        losses: list[float] = []
        self.net.train()
        bar = tqdm(total=stop, initial=self.step, desc=f"train {self.name}", disable=not progress)
        with governed(cfg.threads) as governor, bar:
            while self.step < stop:
                with governor.step():
                    losses.append(self.train_step())
                bar.update(1)
                if self.step % every == 0 or self.step == cfg.steps:
                    row = {"step": float(self.step), "loss": float(np.mean(losses))}
                    row["lr"] = float(self.lr.get_last_lr()[0])
                    if self.data.held_out is not None:
                        row["val_loss"] = self.val_loss(self.data.held_out)
                    self.log.append(row)
                    bar.set_postfix(loss=f"{row['loss']:.4f}", threads=governor.threads)
                    losses = []
                if self.step % SAVE_EVERY == 0 and self.step < stop:
                    save_checkpoint(self.state(), out / FILENAME)
        log.debug("train %s: torch threads %s", self.name, governor.describe())
        save_checkpoint(self.state(), out / FILENAME)

    def train_step(self) -> float:
        """One optimiser step on the step's own batch and noise (both from its seed)."""
        seed = step_seed(self.cfg.seed, self.step)
        rows = np.random.default_rng(seed).integers(0, len(self.data.train), self.cfg.batch_size)
        loss = self.loss(self.data.train.batch(rows), torch.Generator().manual_seed(seed))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.lr.step()
        self.ema.step(self.net.parameters())
        self.step += 1
        return loss.item()


def write_log(rows: list[dict[str, float]], path: Path) -> None:
    """The loss log as CSV (step, loss, val_loss, lr): `dvc plots` draws it."""
    keys = ["step", "loss", "val_loss", "lr"]
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (int(row[k]) if k == "step" else row.get(k, "")) for k in keys})


def train(
    cfg: ExperimentConfig,
    data: ExperimentData,
    out: Path,
    *,
    name: str = "experiment",
    resume: Path | None = None,
    until: int | None = None,
    metrics: Path | None = None,
    plot: Path | None = None,
    progress: bool = False,
) -> TrainReport:
    """Train experiment `name` on `data`; the checkpoint goes to `out`/checkpoint.pt.

    `resume`: a checkpoint of the same experiment to continue from. `until`: stop after that
    many steps (the checkpoint then resumes to `steps`). `metrics` and `plot`: where the run's
    summary JSON and loss CSV go.
    """
    check_experiment(cfg, f"experiments.{name}")
    if (
        "depth" in cfg.obs
        and ((data.record(cfg)["features"] or {}).get("depth") or {}).get("normalize") == "episode"
    ):
        log.warning(
            "%s: depth is normalised per episode in this dataset: the policy will train and "
            "evaluate, but S2Policy cannot run it on live frames",
            name,
        )
    trainer = Trainer(cfg, data, name)
    if resume is not None:
        trainer.resume(resume)
    start, t0 = trainer.step, time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    trainer.run(out, until=until, progress=progress)
    seconds = time.perf_counter() - t0
    report = TrainReport(name, out, trainer.step, seconds, trainer.log)
    if plot is not None:
        write_log(trainer.log, plot)
    if metrics is not None:
        last = trainer.log[-1] if trainer.log else {}
        summary = {
            "steps": trainer.step,
            "loss": last.get("loss"),
            "first_loss": trainer.log[0]["loss"] if trainer.log else None,
            "val_loss": last.get("val_loss"),
            "seconds": round(seconds, 2),
            "steps_per_second": round((trainer.step - start) / seconds, 3) if seconds else None,
            "train_episodes": len(data.split.train),
            "held_out_episodes": len(data.split.held_out),
            "train_windows": len(data.train),
            "parameters": sum(p.numel() for p in trainer.net.parameters()),
        }
        metrics.parent.mkdir(parents=True, exist_ok=True)
        metrics.write_text(json.dumps(summary, indent=2) + "\n")
    return report
