"""Benchmark: the model stages with the per-episode feature cache (#22): a killed stage resumed,
and a grown source.

    .venv/bin/python benchmarks/scale.py [--episodes 200] [--new 10] [--kill-episodes 40]
        [--frames 8] [--size 64] [--threads 1] [--workdir DIR]
    .venv/bin/python benchmarks/scale.py --growth [--growth-episodes 100,10000]
        [--growth-frames 200000] [--size 64] [--batch 8] [--frames-per-task 64] [--workdir DIR]

Smoke models (`s2 models tiny`), the models in the stage's own process (`--local`), sources
from the HDF5 sample (one camera, --size px, --frames frames a demo; demo i is the same frames
whatever the demo count), imported as `s2 import hdf5` does. torch runs on --threads threads
(`ray.threads_per_actor`; on a shared 2-core machine one thread is the steady choice).

1. Kill at 90%: `s2 segment --local` over --kill-episodes episodes, in a process of its own,
   SIGKILLed from outside once 90% of its episodes are kept in the cache (polled every 10 ms),
   then run again: the fraction of the episodes the re-run computed (what was in flight, and
   what was left), and whether its store equals a cold run's byte for byte (every file).
2. Growth, for depth@ and segment@: a cold run over the grown source (--episodes + --new
   episodes, every one computed, the cache empty), then the re-run a user makes after adding
   --new episodes to a source whose --episodes episodes were computed before: the cache holds
   exactly those (the cold run's entries less the new episodes', as a run on the smaller source
   would have left it). Also the run over the same store with every episode cached: the fixed
   cost (start-up, keys, weights hashed, the copy of every episode into the store). Each
   re-run's store is compared with the cold run's byte for byte.

Library calls in this process (no interpreter start-up) for the growth timings; wall times
include the store's commit. The machine is shared: the load average is printed. Ratios last.

`--growth` (instead of 1. and 2.): the cost of episodes themselves. The same --growth-frames
frames as few long episodes and as many short ones (--growth-episodes: the counts), each count
in a process of its own, a cold feature cache: import -> depth -> segment -> assemble (library
calls), timed per stage; then per extra episode, per stage, (t_many - t_few) / (n_many - n_few)
in ms: what an episode costs beyond its frames' own cost. Also each run's peak RSS, the files
of each store, and, for the most episodes, `dvc status` and a no-op `dvc repro` in a git + DVC
repository whose stages have run (its depth@ and segment@ from the run's cache). A short
episode's last model batch is partial (20 frames in batches of 8: 8, 8, 4), and a frame's bits
depend on its batch (docs/DESIGN.md, "What is reproducible"), so that partial batch is part of
the episode's own cost; --batch sets the batch size of both model stages to show it.
"""

from __future__ import annotations

# ruff: noqa: E402  (the imports follow the sys.path fix below)
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import argparse
import dataclasses
import json
import logging
import os
import re
import resource
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from functools import partial

import yaml

from pipeline.config import (
    CacheConfig,
    Hdf5SourceConfig,
    Params,
    depth_stage,
    parse_params,
    parse_section,
    segment_stage,
    to_dict,
)
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.models.tiny import write_tiny_models
from pipeline.prompt import Prompt
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.cache import Plan, plan
from pipeline.stages.depth import build_depth, depth_key
from pipeline.stages.report import StageReport
from pipeline.stages.segment import build_masks, segment_key
from pipeline.store import Store

REPO = _HERE.parent
CAM = "robot0_eye_in_hand_image"
PROMPT = "rice. bowl."
COUNTS = re.compile(r"\((\d+) computed, (\d+) from the feature cache\)")


def source(root: Path, name: str, demos: int, args: argparse.Namespace) -> Path:
    """An imported store of `demos` sample demos (the first n the same for every count)."""
    h5 = write_sample_hdf5(
        root / f"{name}.hdf5",
        demos=demos,
        seed=7,
        frames=args.frames,
        cameras=(CAM.removesuffix("_image"),),
        size=args.size,
        ground_truth=False,
    )
    out = root / f"{name}.zarr"
    cfg = parse_section(Hdf5SourceConfig, {"kind": "hdf5", "path": str(h5)}, "benchmark")
    import_hdf5(cfg, out)
    return out


def params_dict(models: Path, cache: Path, threads: int) -> dict[str, object]:
    return {
        "models": {"dir": str(models)},
        "sources": {"s": {"kind": "hdf5", "path": "unused.hdf5"}},
        "variants": {"v": {"source": "s", "prompt": PROMPT}},
        "ray": {"enabled": False, "threads_per_actor": threads},
        "cache": {"dir": str(cache)},
    }


def build(stage: str, p: Params, store: Path, out: Path) -> tuple[float, StageReport]:
    start = time.perf_counter()
    if stage == "depth":
        report = build_depth(depth_stage(p), store, out, force=True)
    else:
        report = build_masks(segment_stage(p, "v"), store, out, force=True)
    return time.perf_counter() - start, report


def same_bytes(a: Path, b: Path) -> bool:
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    return fa == fb and all((a / f).read_bytes() == (b / f).read_bytes() for f in fa)


def entries(cache: Path) -> int:
    return sum(1 for _ in cache.rglob("v1/*/*/*.json"))


def kill_at_90(root: Path, models: Path, args: argparse.Namespace) -> dict[str, float]:
    """`s2 segment --local` SIGKILLed at 90% of its episodes kept, then run again."""
    n = args.kill_episodes
    store = source(root, "kill", n, args)
    cache = root / "kill_cache"
    (root / "kill.yaml").write_text(yaml.safe_dump(params_dict(models, cache, args.threads)))
    out = root / "kill_out.zarr"
    cmd = [sys.executable, "-m", "pipeline.cli", "segment", str(store), str(out), "--local"]
    cmd += ["--params", str(root / "kill.yaml"), "--prompt", PROMPT, "--name", "v"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "TQDM_DISABLE": "1"}
    start = time.perf_counter()
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    target = max(1, round(0.9 * n))
    while entries(cache) < target and proc.poll() is None:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_after = time.perf_counter() - start
    kept = entries(cache)
    start = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    rerun = time.perf_counter() - start
    found = COUNTS.search(res.stdout)
    computed = int(found.group(1)) if found else -1
    cold_p = parse_params(params_dict(models, cache, args.threads))
    cold_p = dataclasses.replace(cold_p, cache=CacheConfig(enabled=False))
    cold_s, _ = build("segment", cold_p, store, root / "kill_cold.zarr")
    equal = same_bytes(out, root / "kill_cold.zarr")
    print(
        f"kill: segment@ over {n} episodes x {args.frames} frames SIGKILLed after "
        f"{killed_after:.1f} s with {kept} episodes kept (target {target}); the re-run took "
        f"{rerun:.1f} s (a process: start-up included) and computed {computed} of {n} "
        f"episodes; a cold run (in process) {cold_s:.1f} s; store equal to the cold run's: "
        f"{equal}"
    )
    return {"kill: fraction of episodes the re-run computed": computed / n, "equal": equal}


def growth(
    stage: str, root: Path, models: Path, args: argparse.Namespace, small: Path, grown: Path
) -> dict[str, float]:
    n, new = args.episodes, args.new
    cold_cache, cache = root / f"{stage}_cold_cache", root / f"{stage}_cache"
    p_cold = parse_params(params_dict(models, cold_cache, args.threads))
    cold_s, report = build(stage, p_cold, grown, root / f"{stage}_cold.zarr")
    assert report.computed == n + new, report.summary()
    # The cache a run over the n-episode source leaves: the cold run's entries of its episodes.
    p = parse_params(params_dict(models, cache, args.threads))
    before = set(_plan(stage, p, small).keys)
    after = _plan(stage, p_cold, grown)
    assert before < set(after.keys), "the grown source does not hold the small one's episodes"
    for key in before:
        for suffix in (".json", ".npz"):
            target = Path(str(after.cache.path(key, suffix)).replace(str(cold_cache), str(cache)))
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(after.cache.path(key, suffix), target)
    grow_s, report = build(stage, p, grown, root / f"{stage}_grown.zarr")
    assert (report.computed, report.cached) == (new, n), report.summary()
    equal = same_bytes(root / f"{stage}_grown.zarr", root / f"{stage}_cold.zarr")
    all_s, report = build(stage, p, grown, root / f"{stage}_all.zarr")
    assert report.computed == 0, report.summary()
    load_s = model_load(stage, p)
    print(
        f"growth {stage}@: cold over {n + new} episodes {cold_s:.2f} s; {n} cached + {new} new "
        f"{grow_s:.2f} s (store equal to the cold run's: {equal}); all {n + new} cached "
        f"{all_s:.2f} s (the fixed cost: start-up, keys, the copy of every episode); loading "
        f"the models, which a run computing anything does, {load_s:.2f} s"
    )
    return {
        f"growth {stage}@: re-run / cold": grow_s / cold_s,
        f"growth {stage}@: all cached / cold (the fixed cost)": all_s / cold_s,
        f"growth {stage}@: (re-run - all cached - model load) / cold": (grow_s - all_s - load_s)
        / cold_s,
        f"growth {stage}@: new / all episodes (what that could be at best)": new / (n + new),
        "equal": equal,
    }


def model_load(stage: str, p: Params) -> float:
    """Seconds to load the stage's models once, as its worker does."""
    start = time.perf_counter()
    if stage == "depth":
        SpatialSemanticEncoder(p.models, None, p.depth).depth_model  # noqa: B018
    else:
        encoder = SpatialSemanticEncoder(p.models, p.segment, None)
        encoder.detector  # noqa: B018
        encoder.segmenter  # noqa: B018
    return time.perf_counter() - start


def _plan(stage: str, p: Params, store: Path) -> Plan:
    """The stage's cache keys for `store` (its own key rule, `pipeline.stages.cache`)."""
    if stage == "depth":
        key = depth_key(depth_stage(p), SpatialSemanticEncoder(p.models, None, p.depth))
    else:
        encoder = SpatialSemanticEncoder(p.models, p.segment, None)
        key = segment_key(segment_stage(p, "v"), encoder, Prompt.parse(PROMPT))
    assert key is not None
    return plan(key, Store(store), [CAM], check=False)


GROWTH_STAGES = ("import", "depth", "segment", "assemble")


def growth_child(root: Path, models: Path, n: int, frames: int, args: argparse.Namespace) -> None:
    """One count's run (in a process of its own, for its peak RSS): prints one JSON line."""
    from pipeline.config import assemble_stage
    from pipeline.stages.assemble import build_dataset

    work = root / f"g{n}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    h5 = write_sample_hdf5(
        work / "src.hdf5",
        demos=n,
        seed=7,
        frames=frames,
        cameras=(CAM.removesuffix("_image"),),
        size=args.size,
        ground_truth=False,
    )
    data = params_dict(models, work / "cache", args.threads)
    data["ray"] = {**data["ray"], "frames_per_task": args.frames_per_task}  # type: ignore[dict-item]
    data["depth"] = {"batch_size": args.batch}
    data["segment"] = {"batch_size": args.batch}
    p = parse_params(data)
    cfg = parse_section(Hdf5SourceConfig, {"kind": "hdf5", "path": str(h5)}, "benchmark")
    stores = {k: work / f"{k}.zarr" for k in GROWTH_STAGES}
    steps: dict[str, Callable[[], object]] = {
        "import": lambda: import_hdf5(cfg, stores["import"]),
        "depth": lambda: build_depth(depth_stage(p), stores["import"], stores["depth"]),
        "segment": lambda: build_masks(segment_stage(p, "v"), stores["import"], stores["segment"]),
        "assemble": lambda: build_dataset(
            assemble_stage(p, "v"),
            stores["import"],
            stores["depth"],
            stores["segment"],
            stores["assemble"],
        ),
    }
    seconds = {}
    for name, step in steps.items():
        start = time.perf_counter()
        step()
        seconds[name] = time.perf_counter() - start
    out = {
        "episodes": n,
        "frames": n * frames,
        "seconds": seconds,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "files": {k: sum(1 for f in v.rglob("*") if f.is_file()) for k, v in stores.items()},
        "load": os.getloadavg()[0],
    }
    print(json.dumps(out), flush=True)


def dvc_noop(root: Path, models: Path, n: int, args: argparse.Namespace) -> dict[str, float]:
    """`dvc repro` of the count-n source in a git + DVC repository (depth@ and segment@ from
    that run's cache), then `dvc status` and a no-op `dvc repro`, timed."""
    work = root / f"g{n}"
    repo = root / "repo"
    shutil.rmtree(repo, ignore_errors=True)
    repo.mkdir()
    shutil.copy(REPO / "dvc.yaml", repo / "dvc.yaml")
    for name in ("stages", "pipeline", "trainer", "s2-zarr-codecs"):  # dvc.yaml's code deps
        shutil.copytree(REPO / name, repo / name, ignore=shutil.ignore_patterns("__pycache__"))
    (repo / "data/raw").mkdir(parents=True)
    os.link(work / "src.hdf5", repo / "data/raw/s.hdf5")
    shutil.copytree(models, repo / "weights")
    data = params_dict(Path("weights"), work / "cache", args.threads)
    data["sources"] = {"s": {"kind": "hdf5", "path": "data/raw/s.hdf5"}}
    data["ray"] = {**data["ray"], "frames_per_task": args.frames_per_task}  # type: ignore[dict-item]
    data["depth"] = {"batch_size": args.batch}
    data["segment"] = {"batch_size": args.batch}
    data["experiments"] = {}
    parsed = parse_params(data)  # every key the stages list, as validated
    data["models"] = {**to_dict(parsed.models), "dir": "weights"}
    data["depth"], data["segment"] = to_dict(parsed.depth), to_dict(parsed.segment)
    (repo / "params.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    env = {**os.environ, "PYTHONPATH": str(repo), "TQDM_DISABLE": "1"}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"

    def sh(*cmd: str) -> float:
        start = time.perf_counter()
        res = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True)
        if res.returncode != 0:
            sys.exit(f"{' '.join(cmd)} failed:\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}")
        return time.perf_counter() - start

    for cmd in (
        ("git", "init", "-q"),
        ("git", "config", "user.email", "bench@example.com"),
        ("git", "config", "user.name", "bench"),
    ):
        sh(*cmd)
    dvc = (sys.executable, "-m", "dvc")
    sh(*dvc, "init", "-q")
    sh(*dvc, "config", "core.analytics", "false")
    full = sh(*dvc, "repro")
    return {
        "dvc repro (cached features)": full,
        "dvc status": sh(*dvc, "status"),
        "dvc repro (no-op)": sh(*dvc, "repro"),
    }


def growth_counts(
    root: Path, models: Path, args: argparse.Namespace
) -> tuple[bool, dict[str, float]]:
    """Each count in a child process; per extra episode ms per stage, RSS, files, DVC."""
    counts = sorted(int(c) for c in args.growth_episodes.split(","))
    runs = []
    for n in counts:
        frames = max(1, args.growth_frames // n)
        cmd = [sys.executable, __file__, "--growth-child", f"{n},{frames}", "--workdir", str(root)]
        cmd += ["--size", str(args.size), "--threads", str(args.threads), "--batch"]
        cmd += [str(args.batch), "--frames-per-task", str(args.frames_per_task)]
        env = {**os.environ, "PYTHONPATH": str(REPO), "TQDM_DISABLE": "1"}
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if res.returncode != 0:
            sys.exit(f"growth run of {n} episodes failed:\n{res.stderr[-3000:]}")
        got = json.loads(res.stdout.strip().splitlines()[-1])
        runs.append(got)
        secs = ", ".join(f"{k} {v:.1f} s" for k, v in got["seconds"].items())
        print(
            f"growth: {n} episodes x {frames} frames ({args.size} px, batch {args.batch}, "
            f"{args.frames_per_task} frames per task): {secs}; peak RSS "
            f"{got['peak_rss_mib']:.0f} MiB; files per store {got['files']}; load "
            f"{got['load']:.1f} at its end",
            flush=True,
        )
    few, many = runs[0], runs[-1]
    extra = many["episodes"] - few["episodes"]
    ratios: dict[str, float] = {}
    for stage in GROWTH_STAGES:
        per = (many["seconds"][stage] - few["seconds"][stage]) / extra * 1000
        ratios[f"growth {stage}: ms per extra episode"] = per
    ratios["growth: peak RSS many / few"] = many["peak_rss_mib"] / few["peak_rss_mib"]
    ratios["growth: most files in a store"] = max(many["files"].values())
    dvc_s = dvc_noop(root, models, many["episodes"], args)
    print(
        f"growth: DVC over the {many['episodes']}-episode source: "
        + "; ".join(f"{k} {v:.2f} s" for k, v in dvc_s.items()),
        flush=True,
    )
    ratios["growth: dvc status s"] = dvc_s["dvc status"]
    ratios["growth: no-op dvc repro s"] = dvc_s["dvc repro (no-op)"]
    return True, ratios


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200, help="episodes computed before growth")
    ap.add_argument("--new", type=int, default=10, help="episodes added")
    ap.add_argument("--kill-episodes", type=int, default=40, help="episodes of the kill run")
    ap.add_argument("--frames", type=int, default=8, help="frames per episode")
    ap.add_argument("--size", type=int, default=64, help="frame side, px")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (threads_per_actor)")
    ap.add_argument("--workdir", type=Path, help="keep the stores here (default: a temp dir)")
    ap.add_argument("--growth", action="store_true", help="measure the cost of episodes instead")
    ap.add_argument("--growth-episodes", default="100,10000", help="episode counts, few,many")
    ap.add_argument("--growth-frames", type=int, default=200000, help="frames of each count")
    ap.add_argument("--batch", type=int, default=8, help="--growth: both stages' batch_size")
    ap.add_argument("--frames-per-task", type=int, default=64, help="--growth: ray.frames_per_task")
    ap.add_argument("--growth-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    os.environ.setdefault("TQDM_DISABLE", "1")
    root = Path(args.workdir or tempfile.mkdtemp(prefix="s2-scale-"))
    root.mkdir(parents=True, exist_ok=True)
    start, load = time.perf_counter(), os.getloadavg()[0]
    models = root / "models"
    if not models.exists():
        write_tiny_models(models)
    if args.growth_child:
        n, frames = (int(v) for v in args.growth_child.split(","))
        growth_child(root, models, n, frames, args)
        return 0
    ratios: dict[str, float] = {}
    equal = True
    if args.growth:
        equal, ratios = growth_counts(root, models, args)
    else:
        runs: list[Callable[[], dict[str, float]]] = [partial(kill_at_90, root, models, args)]
        small = source(root, "small", args.episodes, args)
        grown = source(root, "grown", args.episodes + args.new, args)
        runs += [partial(growth, s, root, models, args, small, grown) for s in ("depth", "segment")]
        for run in runs:
            got = run()
            equal = equal and bool(got.pop("equal"))
            ratios.update(got)
    print(
        f"machine: {os.cpu_count()} cores, load average {load:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end; {time.perf_counter() - start:.0f} s in all; "
        f"stores in {root}"
    )
    if not args.growth:
        print(f"every store equal to its cold run's, byte for byte: {equal}")
    for name, value in ratios.items():
        print(f"{name}: {value:.3f}")
    if args.workdir is None:
        shutil.rmtree(root, ignore_errors=True)
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())
