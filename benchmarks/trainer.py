"""Benchmark: the trainer's data loading, its loop against a bare loop, and S2Policy latency.

    .venv/bin/python benchmarks/trainer.py [--steps 3] [--batch 64] [--episodes 20] [--frames 100]

A spatial-semantic dataset of textured, noisy 128x128 masks and depth maps (written with the
store writer, statistics as assemble writes them) feeds the default experiment (ResNet-18,
U-Net [256, 512, 1024], horizon 16, 2 observation steps) at batch 64, on CPU:

- data loading per batch (`WindowSet.batch`: gathers, normalisation, tensors) as a fraction of
  the full training step (goal <= 10%);
- steps/s of the trainer's loop (`Trainer.run`) against a bare loop of the same network,
  optimiser and EMA on random tensors prepared beforehand;
- `S2Policy.predict` on two raw frames with real-size, randomly initialised feature models
  (Grounding DINO tiny, SAM2.1 hiera-tiny, Depth-Anything-V2-Small; benchmarks/features.py
  builds them into --workdir), split into feature extraction and DDIM sampling (16 steps).

Ratios are printed last.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.features import build_models, make_frames
from pipeline import schema
from pipeline.config import DepthConfig, ExperimentConfig, ModelsConfig, SegmentConfig
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.store import StoreWriter, stats
from trainer.data import load_experiment
from trainer.model import diffusion_loss, make_scheduler
from trainer.policy import S2Policy
from trainer.train import Trainer, make_ema

CAMERA = "robot0_eye_in_hand_image"


def write_dataset(path: Path, episodes: int, frames: int, models: dict[str, object]) -> None:
    """Textured noisy masks (blobs) and depth (gradients + noise), smooth low-dim and actions."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:128, 0:128] / 128.0
    per: dict[str, list[dict[str, np.ndarray]]] = {"action": [], "robot0_eef_pos": []}
    with StoreWriter(path, "dataset") as w:
        for _ in range(episodes):
            t = np.linspace(0, 1, frames)[:, None, None]
            cx, cy = 0.3 + 0.4 * t, 0.5 + 0.2 * np.sin(6 * t)
            mask = ((xx - cx) ** 2 + (yy - cy) ** 2 < 0.02).astype(np.float32)
            depth = np.clip(0.5 * xx + 0.3 * yy + rng.normal(0, 0.05, (frames, 128, 128)), 0, 1)
            z = np.stack([mask, depth], 1).astype(np.float16)
            pos = np.cumsum(rng.normal(0, 0.01, (frames, 3)), 0).astype(np.float32)
            action = np.diff(pos, axis=0, append=pos[-1:]).repeat(4, 1).astype(np.float32)
            w.write_episode(
                {schema.spatial_semantic_key(CAMERA): z, "robot0_eef_pos": pos, "action": action}
            )
            per["action"].append(stats.episode_stats(action))
            per["robot0_eef_pos"].append(stats.episode_stats(pos))
        for key, eps in per.items():
            for stat, values in stats.stack(eps).items():
                w.set_meta(schema.stats_key(key, stat), values)
        w.commit(
            schema.provenance(
                params={},
                source={"sha256": "bench"},
                models=models,
                cameras=[CAMERA],
                channels=list(schema.CHANNELS),
                lowdim=["robot0_eef_pos"],
                prompt="rice. bowl.",
                segment=dataclasses.asdict(SegmentConfig()),
                depth=dataclasses.asdict(DepthConfig()),
            )
        )


def time_steps(fn: object, n: int) -> float:
    assert callable(fn)
    fn()  # warm-up
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=3, help="timed training steps per loop")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "s2-bench-models")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    build_models(args.workdir)
    encoder = SpatialSemanticEncoder(
        ModelsConfig(dir=str(args.workdir)),
        SegmentConfig(box_threshold=0.0, max_detections=4),
        DepthConfig(),
    )
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(tmp) / "bench.zarr"
        write_dataset(ds, args.episodes, args.frames, encoder.provenance()["models"])
        cfg = ExperimentConfig(
            variant="bench", steps=args.steps + 1, batch_size=args.batch, val_ratio=0.0
        )
        data = load_experiment(cfg, dataset=ds)
        rng = np.random.default_rng(0)
        rows = [rng.integers(0, len(data.train), args.batch) for _ in range(args.steps + 1)]
        it = iter(rows * 2)
        load_s = time_steps(lambda: data.train.batch(next(it)), args.steps)

        trainer = Trainer(cfg, data, "bench")
        t = time.perf_counter()
        trainer.run(Path(tmp) / "model")  # steps + 1, checkpoint at the end
        ours_s = (time.perf_counter() - t) / (args.steps + 1)

        # The bare loop: same network, optimiser, EMA; random tensors made beforehand.
        bare = Trainer(cfg, data, "bare")
        b = data.train.batch(rows[0])
        images, lowdim, action = (torch.randn_like(x) for x in (b.images, b.lowdim, b.action))
        sched, ema = make_scheduler(), make_ema(bare.net)
        gen = torch.Generator().manual_seed(0)

        def bare_step() -> None:
            loss = diffusion_loss(bare.net, sched, images, lowdim, action.clamp(-1, 1), gen)
            bare.opt.zero_grad(set_to_none=True)
            loss.backward()
            bare.opt.step()
            ema.step(bare.net.parameters())

        bare_s = time_steps(bare_step, args.steps)
        policy = S2Policy.load(
            Path(tmp) / "model", models=ModelsConfig(dir=str(args.workdir)), check_weights=False
        )
        frames = make_frames(2, 128, 128)
        low = np.zeros((2, 3), np.float32)
        policy.predict(frames, low)  # warm-up: loads the models
        lat = [policy.predict(frames, low) is not None and policy.latency for _ in range(2)]
        feats = min(x.features_s for x in lat if x)
        sampling = min(x.sampling_s for x in lat if x)
    print(
        f"threads {args.threads}, batch {args.batch}, default model "
        f"({sum(p.numel() for p in trainer.net.parameters()) / 1e6:.1f} M parameters)"
    )
    print(f"data loading per batch      {load_s * 1000:8.1f} ms")
    print(f"training step, our loop     {ours_s:8.2f} s  ({1 / ours_s:.3f} steps/s)")
    print(f"training step, bare loop    {bare_s:8.2f} s  ({1 / bare_s:.3f} steps/s)")
    print(f"S2Policy.predict features   {feats:8.2f} s  (Grounded-SAM2 + Depth-Anything, 2 frames)")
    print(f"S2Policy.predict sampling   {sampling:8.2f} s  (DDIM, {policy.inference_steps} steps)")
    print(f"ratio data loading / training step: {load_s / ours_s:.3f}  (goal <= 0.10)")
    print(f"ratio our loop / bare loop steps/s: {bare_s / ours_s:.3f}")
    print(f"ratio features / predict total:     {feats / (feats + sampling):.3f}")


if __name__ == "__main__":
    main()
