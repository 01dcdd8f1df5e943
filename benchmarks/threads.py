"""Benchmark: torch's thread policy on a shared machine, quiet and beside busy processes.

    .venv/bin/python benchmarks/threads.py [--seconds 12] [--loads 0 1 5]

Two kinds of torch work, each with the project's defaults against the settings it replaced,
on a quiet machine and beside `--loads` CPU-bound processes (`yes > /dev/null`, started and
stopped here by their ids):

- a training step of the default experiment (ResNet-18 + U-Net [256, 512, 1024], batch 32,
  36 px, mask + depth): `ThreadGovernor` (the trainer's default) against torch's default of
  every core and against 1 thread;
- a depth@ frame (Depth-Anything-V2-Small architecture, random weights, batches of 4 at 196
  px): the defaults (one actor per core, 1 thread each: here 2 worker processes) against the
  replaced ones (one actor on every core's threads).

Each setting runs in its own process for `--seconds` after a warm-up; a training step's cost
is the mean over every step (probes included), a depth frame's the wall time over frames
done by all workers. Printed last: each cost over the same setting's quiet cost, and the
defaults against the best fixed setting under each load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the project, not benchmarks/pipeline.py, is `pipeline`
TRAIN = {"governor (default)": "auto", "all cores (old default)": "all", "1 thread": "1"}
DEPTH = {"2 actors x 1 thread (default)": (2, 1), "1 actor x 2 threads (old default)": (1, 2)}


def train_worker(mode: str, seconds: float) -> dict[str, float]:
    import torch

    from pipeline.execution.threads import ThreadGovernor
    from pipeline.process import cores
    from trainer.model import ModelSpec, PolicyNet, diffusion_loss, make_scheduler

    fixed = {"all": cores(), "1": 1}.get(mode)
    governor = ThreadGovernor(cores(), fixed=fixed)
    torch.manual_seed(0)
    spec = ModelSpec(
        in_channels=2, image_hw=(36, 36), lowdim_dim=9, action_dim=7, horizon=16, n_obs_steps=2
    )
    net = PolicyNet(spec)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, fused=True)
    sched, gen = make_scheduler(), torch.Generator().manual_seed(0)
    images = torch.rand(32, 2, 2, 36, 36)
    lowdim, action = torch.randn(32, 2, 9), torch.rand(32, 16, 7) * 2 - 1

    def step() -> None:
        loss = diffusion_loss(net, sched, images, lowdim, action, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(2):
        step()
    times: list[float] = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t = time.perf_counter()
        with governor.step():
            step()
        times.append(time.perf_counter() - t)
    return {"cost": sum(times) / len(times), "steps": len(times), "threads": governor.threads}


def depth_worker(threads: int, seconds: float) -> dict[str, float]:
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(DepthAnythingConfig()).eval()
    x = torch.rand(4, 3, 196, 196)
    with torch.inference_mode():
        model(pixel_values=x)
        frames, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            model(pixel_values=x)
            frames += 4
    return {"frames": frames, "seconds": time.perf_counter() - start}


def spawn(*args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TRANSFORMERS_VERBOSITY": "error"}
    cmd = [sys.executable, __file__, "--worker", *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)


def result(proc: subprocess.Popen[str]) -> dict[str, float]:
    out, _ = proc.communicate()
    if proc.returncode:
        raise SystemExit(f"benchmark worker failed: {proc.args!r}")
    return dict(json.loads(out.strip().splitlines()[-1]))


def measure(seconds: float) -> dict[str, float]:
    costs: dict[str, float] = {}
    for name, mode in TRAIN.items():
        r = result(spawn("train", mode, str(seconds)))
        costs[f"train step, {name}"] = r["cost"]
        print(f"    train step, {name}: {r['cost']:.3f} s (ends on {r['threads']:g} threads)")
    for name, (workers, threads) in DEPTH.items():
        procs = [spawn("depth", str(threads), str(seconds)) for _ in range(workers)]
        rs = [result(p) for p in procs]
        per_frame = max(r["seconds"] for r in rs) / sum(r["frames"] for r in rs)
        costs[f"depth frame, {name}"] = per_frame
        print(f"    depth frame, {name}: {per_frame * 1e3:.0f} ms")
    return costs


def main() -> None:
    if sys.argv[1:2] == ["--worker"]:
        kind, arg, seconds = sys.argv[2], sys.argv[3], float(sys.argv[4])
        out = train_worker(arg, seconds) if kind == "train" else depth_worker(int(arg), seconds)
        print(json.dumps(out))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=12.0, help="timed seconds per setting")
    ap.add_argument("--loads", type=int, nargs="+", default=[0, 1, 5], help="busy processes")
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores; load average before: {os.getloadavg()[0]:.1f}")
    table: dict[int, dict[str, float]] = {}
    for load in sorted(set(args.loads) | {0}):
        busy = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(load)]
        try:
            print(f"  beside {load} busy process(es):")
            table[load] = measure(args.seconds)
        finally:
            for proc in busy:
                proc.kill()
                proc.wait()
    quiet = table[0]
    print("\ncost / the same setting's quiet cost (and / the default's quiet cost):")
    for load, costs in table.items():
        if load == 0:
            continue
        for name, cost in costs.items():
            default = next(k for k in costs if k.startswith(name.split(",")[0]) and "default)" in k)
            print(
                f"  load {load}: {name}: {cost / quiet[name]:.2f}x "
                f"({cost / quiet[default]:.2f}x the default's quiet cost)"
            )
    print("\nthe defaults / the best fixed setting under the same load (<= 1.0: no loss):")
    for load, costs in table.items():
        for kind, default in (
            ("train step", "governor (default)"),
            ("depth frame", "2 actors x 1 thread (default)"),
        ):
            others = [c for k, c in costs.items() if k.startswith(kind) and default not in k]
            print(f"  load {load}: {kind}: {costs[f'{kind}, {default}'] / min(others):.2f}")


if __name__ == "__main__":
    main()
