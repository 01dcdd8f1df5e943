"""evaluate@<experiment>: offline action error of a trained policy, without a simulator.

For evenly spaced windows of a set of episodes the policy samples an action chunk from the
window's observations (DDIM, EMA weights, centre crops, fixed noise) and the executed steps
are compared with the demonstration's: mean squared error in the normalised space (each
action dimension scaled to [-1, 1] by the training statistics, so dimensions weigh alike) and
in the actions' own units. The sets are the training variant's held-out episodes and every
episode of each variant in `eval_on`, seen through that variant's own features: trained on
rice, evaluated on cereal episodes masked with the cereal prompt, the category-transfer
check. Writes a metrics JSON (`dvc metrics show`) and the error per executed step for each set
as CSV files, which `dvc plots` draws.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline.execution.threads import governed
from pipeline.store import Store
from pipeline.store.reader import check_recorded
from trainer.checkpoint import checkpoint_path, load_checkpoint
from trainer.data import load_eval_set
from trainer.episodes import imported_of
from trainer.policy import S2Policy
from trainer.windows import WindowSet

BATCH = 64
HELD_OUT = "held_out"


@dataclass
class EvalReport:
    experiment: str
    sets: dict[str, dict[str, Any]] = field(default_factory=dict)

    def summary(self) -> str:
        return ", ".join(f"{k} mse {v['mse']:.4f}" for k, v in self.sets.items()) or "no sets"


def evaluate_set(
    policy: S2Policy,
    windows: WindowSet,
    *,
    max_windows: int | None,
    seed: int = 0,
    desc: str = "",
    progress: bool = False,
    threads: int | None = None,
) -> tuple[dict[str, Any], list[float]]:
    """(metrics, mse per executed step) of the policy's chunks on up to `max_windows` windows;
    torch on `threads` threads (None: measured, at most the caller's count)."""
    n = len(windows)
    k = n if max_windows is None else min(n, max_windows)
    rows = np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))
    policy.reset(seed)
    sq, sq_units = [], []
    bar = tqdm(total=len(rows), desc=desc, unit="window", disable=not progress)
    with governed(threads) as governor, bar:
        for start in range(0, len(rows), BATCH):
            batch = windows.batch(rows[start : start + BATCH])
            with governor.step(len(batch.action)):
                pred = policy.executed(policy.act(batch.images, batch.lowdim))
            true = policy.executed(batch.action)
            sq.append(((pred - true) ** 2).numpy())
            inverse = policy.normalizer.action.inverse
            sq_units.append(((inverse(pred) - inverse(true)) ** 2).numpy())
            bar.update(len(batch.action))
    err, err_units = np.concatenate(sq), np.concatenate(sq_units)  # (W, steps, A)
    metrics = {
        "mse": float(err.mean()),
        "mse_action_units": float(err_units.mean()),
        "windows": len(rows),
        "episodes": len(windows.episodes.indices),
    }
    return metrics, [float(v) for v in err.mean(axis=(0, 2))]


def evaluation_sets(
    state: dict[str, Any], datasets: dict[str, Path], policy: S2Policy
) -> dict[str, WindowSet]:
    """The held-out episodes of the training variant (`datasets[variant]`) and every episode of
    the other variants named in `datasets`, shaped as the checkpoint's training data."""
    data, variant = state["data"], state["data"]["variant"]
    rgb = data["obs"] == ["rgb"]
    sets: dict[str, WindowSet] = {}
    for name, path in datasets.items():
        store = Store(path, "dataset")
        target = imported_of(store) if rgb else store
        episodes: Sequence[int] | None = None
        if name == variant:
            check_recorded(
                data["store"],
                target,
                f"policy {state['experiment']}: was trained on",
                "retrain (dvc repro)",
            )
            episodes = data["split"]["held_out"]
            if not episodes:
                continue
        sets[HELD_OUT if name == variant else name] = load_eval_set(
            data,
            policy.normalizer,
            dataset=None if rgb else target.path,
            imported=target.path if rgb else None,
            episodes=episodes,
        )
    return sets


def write_plots(per_step: dict[str, list[float]], folder: Path) -> None:
    """One CSV per set (action_step, mse): `dvc plots` draws the folder as one plot."""
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.csv"):
        old.unlink()
    for name, values in per_step.items():
        with (folder / f"{name}.csv").open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["action_step", "mse"])
            writer.writerows([i, v] for i, v in enumerate(values))


def evaluate(
    checkpoint: Path,
    datasets: dict[str, Path],
    *,
    inference_steps: int | None = None,
    max_windows: int | None = 256,
    out: Path | None = None,
    plots: Path | None = None,
    progress: bool = False,
    device: str = "cpu",
    threads: int | None = None,
) -> EvalReport:
    """Evaluate a checkpoint on the variants' datasets named in `datasets` (its own variant:
    the held-out episodes; the others: all), writing metrics JSON to `out` and per-step CSVs
    into `plots`."""
    path = checkpoint_path(checkpoint)
    state = load_checkpoint(path)
    policy = S2Policy(
        state, source=str(path), inference_steps=inference_steps, features=False, device=device
    )
    report = EvalReport(state["experiment"])
    per_step: dict[str, list[float]] = {}
    for name, windows in evaluation_sets(state, datasets, policy).items():
        report.sets[name], per_step[name] = evaluate_set(
            policy,
            windows,
            max_windows=max_windows,
            desc=f"evaluate {state['experiment']} on {name}",
            progress=progress,
            threads=threads,
        )
    if out is not None:
        result = {**report.sets, "inference_steps": policy.inference_steps}
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
    if plots is not None:
        write_plots(per_step, plots)
    return report
