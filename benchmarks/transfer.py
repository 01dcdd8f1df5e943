"""Benchmark: category transfer in closed loop. RGB, mask-only, depth-only and S² policies are
trained on one instance of the scooping task and run in the simulator on that instance and on
every unseen one.

    .venv/bin/python benchmarks/transfer.py [--quick] [--features ground_truth|models]
        [--workdir DIR] [--out metrics/transfer.json] [--models-dir DIR] [--jobs 2] [--threads 1]

1. Data: the scripted expert's demonstrations of the training instance (`--train-instance`,
   rice; seed 0: episodes 0 .. demos-1) and a few of every instance for the offline error
   (seed 1: the same episodes 1000.. in every instance), written as sample HDF5 files, imported,
   given mask and depth stores (`--features ground_truth`: from the simulator's own
   segmentation and depth; `models`: Grounded-SAM2 and Depth-Anything-V2, which need their
   weights) and assembled, exactly as the DVC stages do.
2. Four experiments on the training dataset, the same recipe but the observation:
   `[rgb]`, `[mask]`, `[depth]`, `[mask, depth]` (S²), trained in `--jobs` processes at once.
3. Each policy in closed loop (`trainer.sim.rollouts`, batched over episodes) on the training
   instance and every unseen one, the same episode seeds everywhere (100000 ..), the prompt
   naming each instance's granules ("rice. bowl." -> "cereal. bowl."); success decided by the
   simulator's state. Beside it the offline action error (`trainer.evaluate`, normalised MSE
   of the executed chunk) on each instance's recorded demonstrations (held-out episodes for the
   training instance).

Prints a table of success rates with Wilson 95% intervals and the offline error, then the
summary and the goals (S² on unseen instances within 10 points of its training-instance
success and at least 80%; RGB on unseen instances at least 40 points below its own). The
goals and each policy's summary go to `--out` as JSON (what `dvc metrics show` shows;
benchmarks/dvc/dvc.yaml runs this as a stage), everything else (per instance, seeds, timings)
to WORKDIR/results.json.
Sized for about 15 minutes on a 2-core CPU; `--quick` is a few minutes and checks only that
everything runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.config import ExperimentConfig, Hdf5SourceConfig, parse_params, parse_section
from pipeline.errors import S2Error
from pipeline.samples.instances import INSTANCES, TRAINING_INSTANCES, UNSEEN_INSTANCES

CAMERA = "robot0_agentview_left"
LOWDIM = ["robot0_eef_pos"]
POLICIES = {"rgb": ["rgb"], "mask": ["mask"], "depth": ["depth"], "s2": ["mask", "depth"]}
LABELS = {"rgb": "RGB", "mask": "mask only", "depth": "depth only", "s2": "S2 (mask+depth)"}
TRAIN_SEED, EVAL_DEMO_SEED, EPISODE_SEED0, NOISE_SEED = 0, 1, 100_000, 0
# The encoder: ResNet-18's first two stages. On 36 px crops they leave a 5x5 feature map for the
# keypoints (ResNet-18's four leave 2x2, too coarse to tell where a bowl is) at a fifth of the
# cost per step (0.09 s against 0.47 s for a batch of 32, one thread).
RESNET_WIDTHS = [32, 64]


@dataclass(frozen=True)
class Size:
    """How big a run is: data, training and evaluation."""

    image: int  # rendered frame side (pixels); the policy sees it as it is
    train_demos: int
    eval_demos: int  # per instance, for the offline error
    steps: int
    batch: int
    lr: float
    warmup: int
    episodes: int  # closed-loop episodes per instance and policy
    unseen: tuple[str, ...]
    inference_steps: int
    eval_windows: int


# 40 px frames, cropped to 36: RESNET_WIDTHS leave a 5x5 feature map. 100 demonstrations and
# 4000 steps: about 7 minutes of training per policy on one thread, two policies at once.
FULL = Size(40, 100, 6, 4000, 32, 1e-3, 50, 50, UNSEEN_INSTANCES, 8, 128)
QUICK = Size(40, 8, 2, 20, 8, 1e-3, 5, 4, UNSEEN_INSTANCES[:2], 4, 16)


def prompt_of(instance: str) -> str:
    return f"{INSTANCES[instance].granule.name}. bowl."


def experiment(size: Size, obs: list[str]) -> ExperimentConfig:
    """The recipe of every policy: the trainer's defaults but small (U-Net, images, steps)."""
    return parse_section(
        ExperimentConfig,
        {
            "variant": "train",
            "obs": obs,
            "camera": f"{CAMERA}_image",
            "lowdim": LOWDIM,
            "steps": size.steps,
            "batch_size": size.batch,
            "lr": size.lr,
            "warmup_steps": size.warmup,
            "down_dims": [32, 64, 128],
            "resnet_widths": RESNET_WIDTHS,
            "val_ratio": 0.05,
            "seed": TRAIN_SEED,
            "inference_steps": size.inference_steps,
            "eval_windows": size.eval_windows,
            "device": "cpu",
        },
        "benchmarks/transfer.py",
    )


# -- data -----------------------------------------------------------------------------------------


def build_dataset(
    work: Path,
    variant: str,
    instance: str,
    demos: int,
    seed: int,
    size: Size,
    features: str,
    models_dir: Path | None,
) -> tuple[Path, bool]:
    """Sample file -> imported store -> depth and mask stores -> dataset, as the stages do;
    with whether smoke (randomly initialised) models made its features."""
    from pipeline.execution import LocalExecutor
    from pipeline.samples.hdf5 import write_sample_hdf5
    from pipeline.sources.hdf5 import import_hdf5
    from pipeline.stages.chain import build_variant

    raw, imported = work / f"raw/{variant}.hdf5", work / f"imported/{variant}.zarr"
    out = work / f"datasets/{variant}.zarr"
    for folder in ("raw", "imported", "datasets", f"features/{variant}"):
        (work / folder).mkdir(parents=True, exist_ok=True)
    write_sample_hdf5(
        raw, instance=instance, demos=demos, seed=seed, cameras=[CAMERA], size=size.image,
        force=True,
    )  # fmt: skip
    import_hdf5(Hdf5SourceConfig(kind="hdf5", path=str(raw)), imported, force=True)
    models = {"dir": str(models_dir)} if models_dir else {}
    params = parse_params(
        {
            "models": models,
            "sources": {variant: {"kind": "hdf5", "path": str(raw)}},
            "variants": {variant: {"source": variant, "prompt": prompt_of(instance)}},
            "depth": {"method": features},
            "segment": {"method": features},
            "ray": {"enabled": False},
        },
        "benchmarks/transfer.py",
    )
    depth, mask = work / f"features/{variant}/depth.zarr", work / f"features/{variant}/mask.zarr"
    reports = build_variant(
        params, variant, imported, depth, mask, out, executor=LocalExecutor(), force=True,
        origin="benchmarks/transfer.py",
    )  # fmt: skip
    return out, any(r.smoke for r in reports)


# -- one policy: train, offline error, closed loop ------------------------------------------------


@dataclass(frozen=True)
class Job:
    name: str
    obs: list[str]
    size: Size
    train: Path  # the training dataset
    evals: dict[str, Path]  # instance -> dataset for the offline error
    instances: list[str]  # closed loop: the training instance first
    out: Path
    features: str
    models_dir: Path | None
    threads: int = 1


def run_job(job: Job) -> dict[str, Any]:
    """Train one policy and evaluate it; runs in a worker process on `job.threads` threads."""
    import torch

    torch.set_num_threads(job.threads)
    from trainer.data import load_experiment
    from trainer.evaluate import evaluate
    from trainer.policy import S2Policy
    from trainer.sim import rollouts
    from trainer.train import train

    t0 = time.perf_counter()
    cfg = experiment(job.size, job.obs)
    data = load_experiment(cfg, dataset=job.train, name=job.name)
    report = train(cfg, data, job.out, name=job.name)
    trained = time.perf_counter()
    datasets = {"train": job.train, **job.evals}
    offline = evaluate(job.out, datasets, max_windows=job.size.eval_windows, device="cpu").sets
    options: dict[str, Any] = {"features": job.features == "models" and job.obs != ["rgb"]}
    if job.models_dir:
        from pipeline.config import ModelsConfig

        options["models"] = ModelsConfig(dir=str(job.models_dir))
    policy = S2Policy.load(job.out, **options)
    seeds = list(range(EPISODE_SEED0, EPISODE_SEED0 + job.size.episodes))
    closed = {}
    for instance in job.instances:
        results = rollouts(
            policy, instance, seeds, size=job.size.image, prompt=prompt_of(instance),
            noise_seed=NOISE_SEED,
        )  # fmt: skip
        closed[instance] = {
            "successes": sum(r.success for r in results),
            "episodes": len(results),
            "mean_steps": sum(r.steps for r in results) / len(results),
            "mean_in_target": sum(r.in_target for r in results) / len(results),
        }
    return {
        "policy": job.name,
        "obs": job.obs,
        "train_loss": report.log[-1]["loss"] if report.log else None,
        "train_seconds": round(trained - t0, 1),
        "eval_seconds": round(time.perf_counter() - trained, 1),
        "offline_mse": {k: v["mse"] for k, v in offline.items()},
        "closed_loop": closed,
    }


# -- the table ------------------------------------------------------------------------------------


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of k successes in n trials (95% by default)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def summarise(results: dict[str, dict[str, Any]], train: str, unseen: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, r in results.items():
        c = r["closed_loop"]
        tk, tn = c[train]["successes"], c[train]["episodes"]
        uk = sum(c[u]["successes"] for u in unseen)
        un = sum(c[u]["episodes"] for u in unseen)
        out[name] = {
            "train_success": tk / tn,
            "train_ci": wilson(tk, tn),
            "unseen_success": uk / un if un else None,
            "unseen_ci": wilson(uk, un),
            "drop_points": 100 * (tk / tn - uk / un) if un else None,
        }
    s2, rgb = out.get("s2"), out.get("rgb")
    goals = {}
    if s2 and s2["unseen_success"] is not None:
        goals["s2_unseen_within_10_points"] = abs(s2["drop_points"]) <= 10
        goals["s2_unseen_at_least_80"] = s2["unseen_success"] >= 0.8
    if rgb and rgb["unseen_success"] is not None:
        goals["rgb_unseen_40_points_below"] = rgb["drop_points"] >= 40
    return {"policies": out, "goals": goals}


def table(results: dict[str, dict[str, Any]], train: str, unseen: list[str]) -> list[str]:
    lines = [
        f"{'policy':<16} {'instance':<18} {'success':>8} {'k/n':>7}  {'95% CI':<12} "
        f"{'offline MSE':>11}",
    ]
    for name, r in results.items():
        for inst in [train, *unseen]:
            c = r["closed_loop"][inst]
            k, n = c["successes"], c["episodes"]
            lo, hi = wilson(k, n)
            mse = r["offline_mse"][inst]
            where = f"{inst} (train)" if inst == train else inst
            lines.append(
                f"{LABELS[name]:<16} {where:<18} {100 * k / n:>7.0f}% {k:>3}/{n:<3}  "
                f"[{100 * lo:.0f}, {100 * hi:.0f}]{'':<4} {mse:>11.4f}"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="a few minutes: checks that it runs")
    ap.add_argument("--features", choices=["ground_truth", "models"], default="ground_truth")
    ap.add_argument("--models-dir", type=Path, help="detector/ segmenter/ depth/ (models)")
    ap.add_argument("--train-instance", choices=TRAINING_INSTANCES, default="rice")
    ap.add_argument("--workdir", type=Path, default=Path("data/benchmarks/transfer"))
    ap.add_argument("--out", type=Path, help="metrics JSON (default WORKDIR/metrics.json)")
    ap.add_argument("--jobs", type=int, default=2, help="policies trained at once (processes)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process (1)")
    ap.add_argument("--image", type=int, help="override: rendered frame side, px")
    ap.add_argument("--steps", type=int, help="override: training steps")
    ap.add_argument("--demos", type=int, help="override: training demonstrations")
    ap.add_argument("--episodes", type=int, help="override: closed-loop episodes per instance")
    ap.add_argument(
        "--policies", nargs="+", choices=list(POLICIES), default=list(POLICIES),
        help="which policies to train (all four by default)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    size = QUICK if args.quick else FULL
    overrides = {
        "image": args.image, "steps": args.steps, "train_demos": args.demos,
        "episodes": args.episodes,
    }  # fmt: skip
    size = dataclasses.replace(size, **{k: v for k, v in overrides.items() if v is not None})
    work, train = args.workdir, args.train_instance
    unseen = list(size.unseen)
    t0 = time.perf_counter()
    print(
        f"category transfer: train on {train} ({size.train_demos} demos, {size.steps} steps), "
        f"closed loop on {train} and {', '.join(unseen)}, {size.episodes} episodes each "
        f"(seeds {EPISODE_SEED0}..{EPISODE_SEED0 + size.episodes - 1}), "
        f"{args.features} features, {size.image}x{size.image} {CAMERA}",
        flush=True,
    )
    feats = (size, args.features, args.models_dir)
    try:
        train_ds, smoke = build_dataset(work, "train", train, size.train_demos, TRAIN_SEED, *feats)
        evals = {
            inst: build_dataset(work, inst, inst, size.eval_demos, EVAL_DEMO_SEED, *feats)[0]
            for inst in [train, *unseen]
        }
    except S2Error as exc:
        print(f"transfer: error: {exc}", file=sys.stderr)
        return 2
    data_s = time.perf_counter() - t0
    print(f"data: {data_s:.0f} s", flush=True)
    if smoke:
        print("SMOKE MODELS (randomly initialised): these features and results are NOT meaningful")
    jobs = [
        Job(name, obs, size, train_ds, evals, [train, *unseen], work / f"models/{name}",
            args.features, args.models_dir, max(1, args.threads))
        for name, obs in POLICIES.items()
        if name in args.policies
    ]  # fmt: skip
    results: dict[str, dict[str, Any]] = {}
    ctx = get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=ctx) as pool:
        futures = {pool.submit(run_job, job): job.name for job in jobs}
        for fut in as_completed(futures):
            r = fut.result()
            results[r["policy"]] = r
            print(
                f"{LABELS[r['policy']]}: trained in {r['train_seconds']:.0f} s "
                f"(loss {r['train_loss']:.4f}), evaluated in {r['eval_seconds']:.0f} s",
                flush=True,
            )
    results = {k: results[k] for k in POLICIES if k in results}
    summary = summarise(results, train, unseen)
    for name, r in results.items():  # the offline error beside the success rates
        mse = r["offline_mse"]
        summary["policies"][name]["offline_mse_train"] = mse[train]
        summary["policies"][name]["offline_mse_unseen"] = sum(mse[u] for u in unseen) / len(unseen)
    total = time.perf_counter() - t0
    print()
    print("\n".join(table(results, train, unseen)))
    print()
    for name, s in summary["policies"].items():
        lo, hi = s["unseen_ci"]
        print(
            f"{LABELS[name]:<16} train {100 * s['train_success']:.0f}%, unseen "
            f"{100 * s['unseen_success']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] "
            f"({len(unseen)} x {size.episodes} episodes), drop {s['drop_points']:+.0f} points"
        )
    for goal, ok in summary["goals"].items():
        print(f"goal {goal}: {'PASS' if ok else 'FAIL'}")
    out = args.out or work / "metrics.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    metrics = {  # what `dvc metrics show` shows: the goals and each policy's summary
        "features": args.features,
        "smoke_models": smoke,
        "train_instance": train,
        **summary,
    }
    details = {
        "features": args.features,
        "smoke_models": smoke,
        "train_instance": train,
        "unseen_instances": unseen,
        "size": asdict(size),
        "seeds": {
            "train_demos": TRAIN_SEED,
            "eval_demos": EVAL_DEMO_SEED,
            "episodes": [EPISODE_SEED0, EPISODE_SEED0 + size.episodes - 1],
            "training": TRAIN_SEED,
            "sampling_noise": NOISE_SEED,
        },
        "results": results,
        **summary,
        "seconds": {"data": round(data_s, 1), "total": round(total, 1)},
        "cpus": os.cpu_count(),
    }
    out.write_text(json.dumps(metrics, indent=2) + "\n")
    (work / "results.json").write_text(json.dumps(details, indent=2) + "\n")
    print(f"wrote {out} and {work / 'results.json'}; {total / 60:.1f} min in all")
    # Ratios last: unseen success over training-instance success, per policy.
    for name, s in summary["policies"].items():
        ratio = s["unseen_success"] / s["train_success"] if s["train_success"] else float("nan")
        print(f"ratio unseen/train success, {LABELS[name]}: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
