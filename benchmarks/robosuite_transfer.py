"""Benchmark: category transfer in a real simulator. robosuite's Lift (Panda, OSC_POSE, MuJoCo
on the CPU): RGB and S² policies trained on one cube appearance, run in closed loop on it and on
unseen ones (other colours and textures of the cube, another table).

    scripts/robosuite_env.sh       # once: .venv-robosuite (robosuite 1.4.0, MuJoCo 2.3.7, OSMesa)
    .venv/bin/python benchmarks/robosuite_transfer.py [--quick] [--workdir DIR]
        [--out metrics/transfer-robosuite.json] [--jobs 2] [--policies rgb s2 mask depth]

1. Data, made by the simulator (`benchmarks/robosuite_lift/sim.py`, in .venv-robosuite): the
   scripted expert's demos of the training appearance (`redwood`, robosuite's own cube;
   episodes 0 .. demos-1), and a few of every appearance for the offline error (episodes
   1000 ..), each written as a robomimic image file (agentview RGB, depth in metres, class
   segmentation, states, actions, model XML, env_args), 84 px, frames upright.
2. The project's own path, as the DVC stages run it: `s2 import hdf5` (`import_hdf5`) ->
   ground-truth depth and masks (`method: ground_truth`, prompt "cube. gripper.") -> dataset.
3. The policies (`[rgb]`, `[mask, depth]` = S², optionally `[mask]`, `[depth]`), trained in
   `--jobs` processes at once, each then in closed loop in robosuite (its own `sim.py serve`
   process, JSON lines, batched over episodes) on every appearance, the same episode seeds
   everywhere (100000 ..); success is robosuite's `env._check_success()`.

Prints the table of `benchmarks/transfer.py` (success, Wilson 95% interval, offline MSE), the
summary and the goals (RGB on the training appearance at least 80%, and 40 points lower on
unseen ones; S² on unseen ones within 10 points of its training success and at least 80%).
Goals and summaries go to `--out` (benchmarks/dvc/dvc.yaml's transfer@robosuite), everything
else (per appearance, seeds, timings) to WORKDIR/results.json.
Full: about 30-40 minutes on 2 quiet cores (estimated from per-step costs, see FULL);
`--quick`: a few demos and episodes of tens of steps, checks only that the chain works.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.robosuite_lift.sim import APPEARANCES, CAMERA
from benchmarks.transfer import LABELS, POLICIES, summarise, table
from pipeline.config import ExperimentConfig, Hdf5SourceConfig, parse_params, parse_section
from pipeline.errors import S2Error

LOWDIM = ["robot0_eef_pos", "robot0_gripper_qpos"]
PROMPT = "cube. gripper."
TRAIN_APPEARANCE = "redwood"
UNSEEN = ("greenwood", "blue", "dark_table")  # cube texture, cube colour, table
assert {TRAIN_APPEARANCE, *UNSEEN} <= set(APPEARANCES)
DEFAULT_POLICIES = ["rgb", "s2"]
TRAIN_SEED, EVAL_DEMO_SEED, EPISODE_SEED0, NOISE_SEED = 0, 1, 100_000, 0
RESNET_WIDTHS = [32, 64]
EPISODE_BATCH = 20  # episodes stepped together (one simulator process holds this many envs)


@dataclass(frozen=True)
class Size:
    """How big a run is: data, training and evaluation."""

    image: int  # rendered frame side (pixels)
    train_image: int  # the side the policy sees (resized, then cropped to 90%)
    train_demos: int
    eval_demos: int  # per appearance, for the offline error
    steps: int
    batch: int
    lr: float
    warmup: int
    episodes: int  # closed-loop episodes per appearance and policy
    horizon: int  # closed-loop steps at most (the expert's demos take about 50)
    unseen: tuple[str, ...]
    inference_steps: int
    eval_windows: int


# Estimated on 2 quiet cores from ~65 ms per simulated step with the camera and the numpy
# benchmark's training cost: 116 demos of ~48 steps (~3 min, two recorders), 4000 training steps
# per policy (~9 min, two at once), 40 episodes x 4 appearances x <= 100 steps per policy
# (~15 min, two simulators at once): about 30 minutes. Not yet measured end to end.
FULL = Size(84, 48, 100, 4, 4000, 32, 1e-3, 50, 40, 100, UNSEEN, 8, 128)
QUICK = Size(84, 48, 3, 1, 20, 8, 1e-3, 5, 1, 25, UNSEEN, 4, 16)


def experiment(size: Size, obs: list[str]) -> ExperimentConfig:
    return parse_section(
        ExperimentConfig,
        {
            "variant": "train",
            "obs": obs,
            "camera": f"{CAMERA}_image",
            "lowdim": LOWDIM,
            "image_size": [size.train_image, size.train_image],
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
        "benchmarks/robosuite_transfer.py",
    )


# -- data -----------------------------------------------------------------------------------------


def record_all(work: Path, plan: dict[str, tuple[str, int, int]], size: Size) -> dict[str, Any]:
    """Record every file of `plan` (name -> appearance, demos, seed), two simulators at once."""
    from benchmarks.robosuite_lift.client import SimulatorError, record

    (work / "raw").mkdir(parents=True, exist_ok=True)
    done: dict[str, Any] = {}
    todo = list(plan.items())
    with open(work / "sim.log", "a") as log:
        while todo:
            running = []
            for name, (look, demos, seed) in todo[:2]:
                running.append((name, record(work / f"raw/{name}.hdf5", look, demos, seed,
                                             size.image, log)))  # fmt: skip
            todo = todo[2:]
            for name, proc in running:
                out, _ = proc.communicate()
                if proc.returncode:
                    raise SimulatorError(
                        f"recording {name} failed (status {proc.returncode}); see {work}/sim.log"
                    )
                done[name] = json.loads(out.strip().splitlines()[-1])
    return done


def build_dataset(work: Path, variant: str) -> Path:
    """Recorded file -> imported store -> ground-truth depth and mask stores -> dataset."""
    from pipeline.execution import LocalExecutor
    from pipeline.sources.hdf5 import import_hdf5
    from pipeline.stages.chain import build_variant

    raw, imported = work / f"raw/{variant}.hdf5", work / f"imported/{variant}.zarr"
    out = work / f"datasets/{variant}.zarr"
    for folder in ("imported", "datasets", f"features/{variant}"):
        (work / folder).mkdir(parents=True, exist_ok=True)
    import_hdf5(Hdf5SourceConfig(kind="hdf5", path=str(raw)), imported, force=True)
    params = parse_params(
        {
            "sources": {variant: {"kind": "hdf5", "path": str(raw)}},
            "variants": {variant: {"source": variant, "prompt": PROMPT}},
            "depth": {"method": "ground_truth"},
            "segment": {"method": "ground_truth"},
            "ray": {"enabled": False},
        },
        "benchmarks/robosuite_transfer.py",
    )
    depth, mask = work / f"features/{variant}/depth.zarr", work / f"features/{variant}/mask.zarr"
    build_variant(
        params, variant, imported, depth, mask, out, executor=LocalExecutor(), force=True,
        origin="benchmarks/robosuite_transfer.py",
    )  # fmt: skip
    return out


# -- one policy -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    name: str
    obs: list[str]
    size: Size
    train: Path
    evals: dict[str, Path]  # appearance -> dataset for the offline error
    appearances: list[str]  # closed loop: the training appearance first
    out: Path
    log: Path
    threads: int = 1


def run_job(job: Job) -> dict[str, Any]:
    """Train one policy, its offline error, then the closed loop in robosuite."""
    import torch

    torch.set_num_threads(job.threads)
    from benchmarks.robosuite_lift.client import Simulator, rollouts
    from trainer.data import load_experiment
    from trainer.evaluate import evaluate
    from trainer.policy import S2Policy
    from trainer.train import train

    t0 = time.perf_counter()
    cfg = experiment(job.size, job.obs)
    data = load_experiment(cfg, dataset=job.train, name=job.name)
    report = train(cfg, data, job.out, name=job.name)
    trained = time.perf_counter()
    datasets = {"train": job.train, **job.evals}
    offline = evaluate(job.out, datasets, max_windows=job.size.eval_windows, device="cpu").sets
    policy = S2Policy.load(job.out, features=False)
    seeds = list(range(EPISODE_SEED0, EPISODE_SEED0 + job.size.episodes))
    closed = {}
    with Simulator(job.size.image, job.size.horizon, job.log) as sim:
        for look in job.appearances:
            results = rollouts(
                policy, sim, look, seeds, horizon=job.size.horizon, batch=EPISODE_BATCH,
                noise_seed=NOISE_SEED,
            )  # fmt: skip
            closed[look] = {
                "successes": sum(r.success for r in results),
                "episodes": len(results),
                "mean_steps": sum(r.steps for r in results) / len(results),
                "successful_seeds": [r.seed for r in results if r.success],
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="a few minutes: checks that it runs")
    ap.add_argument("--workdir", type=Path, default=Path("data/benchmarks/transfer-robosuite"))
    ap.add_argument("--out", type=Path, help="metrics JSON (default WORKDIR/metrics.json)")
    ap.add_argument("--jobs", type=int, default=2, help="policies trained at once (processes)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process (1)")
    ap.add_argument("--steps", type=int, help="override: training steps")
    ap.add_argument("--demos", type=int, help="override: training demonstrations")
    ap.add_argument("--episodes", type=int, help="override: closed-loop episodes per appearance")
    ap.add_argument("--horizon", type=int, help="override: closed-loop steps at most")
    ap.add_argument(
        "--policies", nargs="+", choices=list(POLICIES), default=DEFAULT_POLICIES,
        help="which policies to train (rgb and s2 by default)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    size = QUICK if args.quick else FULL
    overrides = {
        "steps": args.steps, "train_demos": args.demos, "episodes": args.episodes,
        "horizon": args.horizon,
    }  # fmt: skip
    size = dataclasses.replace(size, **{k: v for k, v in overrides.items() if v is not None})
    work, train = args.workdir, TRAIN_APPEARANCE
    unseen = list(size.unseen)
    t0 = time.perf_counter()
    print(
        f"category transfer in robosuite Lift: train on {train} ({size.train_demos} demos, "
        f"{size.steps} steps), closed loop on {train} and {', '.join(unseen)}, "
        f"{size.episodes} episodes each (seeds {EPISODE_SEED0}..{EPISODE_SEED0 + size.episodes - 1}"
        f", <= {size.horizon} steps), ground-truth features, {size.image}x{size.image} {CAMERA} "
        f"(policy sees {size.train_image} px)",
        flush=True,
    )
    plan = {"train": (train, size.train_demos, TRAIN_SEED)}
    plan |= {look: (look, size.eval_demos, EVAL_DEMO_SEED) for look in [train, *unseen]}
    try:
        recorded = record_all(work, plan, size)
        sim_s = time.perf_counter() - t0
        print(f"simulator data: {sim_s:.0f} s", flush=True)
        train_ds = build_dataset(work, "train")
        evals = {look: build_dataset(work, look) for look in [train, *unseen]}
    except S2Error as exc:
        print(f"robosuite_transfer: error: {exc}", file=sys.stderr)
        return 2
    data_s = time.perf_counter() - t0
    print(f"data: {data_s:.0f} s", flush=True)
    jobs = [
        Job(name, obs, size, train_ds, evals, [train, *unseen], work / f"models/{name}",
            work / f"sim-{name}.log", max(1, args.threads))
        for name, obs in POLICIES.items()
        if name in args.policies
    ]  # fmt: skip
    results: dict[str, dict[str, Any]] = {}
    ctx = get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=ctx) as pool:
        futures = {pool.submit(run_job, job): job.name for job in jobs}
        for fut in as_completed(futures):
            try:
                r = fut.result()
            except S2Error as exc:  # the simulator failed (its log is named)
                print(f"robosuite_transfer: error: {futures[fut]}: {exc}", file=sys.stderr)
                return 2
            results[r["policy"]] = r
            print(
                f"{LABELS[r['policy']]}: trained in {r['train_seconds']:.0f} s "
                f"(loss {r['train_loss']:.4f}), evaluated in {r['eval_seconds']:.0f} s",
                flush=True,
            )
    results = {k: results[k] for k in POLICIES if k in results}
    summary = summarise(results, train, unseen)
    if "rgb" in summary["policies"]:
        rgb_train = summary["policies"]["rgb"]["train_success"]
        summary["goals"]["rgb_train_at_least_80"] = rgb_train >= 0.8
    for name, r in results.items():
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
    if args.quick:
        print("QUICK RUN: a check that the chain works; these are not the benchmark's figures")
    out = args.out or work / "metrics.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    metrics = {"simulator": "robosuite 1.4.0 Lift", "quick": args.quick,
               "train_appearance": train, **summary}  # fmt: skip
    details = {
        **metrics,
        "unseen_appearances": unseen,
        "size": asdict(size),
        "prompt": PROMPT,
        "seeds": {
            "train_demos": recorded["train"]["demos"],
            "train_demos_failed": recorded["train"]["failed"],
            "eval_demos": {k: v["demos"] for k, v in recorded.items() if k != "train"},
            "episodes": [EPISODE_SEED0, EPISODE_SEED0 + size.episodes - 1],
            "training": TRAIN_SEED,
            "sampling_noise": NOISE_SEED,
        },
        "results": results,
        "seconds": {
            "simulator_data": round(sim_s, 1),
            "data": round(data_s, 1),
            "total": round(total, 1),
        },
        "cpus": os.cpu_count(),
    }
    out.write_text(json.dumps(metrics, indent=2) + "\n")
    (work / "results.json").write_text(json.dumps(details, indent=2) + "\n")
    print(f"wrote {out} and {work / 'results.json'}; {total / 60:.1f} min in all")
    return 0


if __name__ == "__main__":
    sys.exit(main())
