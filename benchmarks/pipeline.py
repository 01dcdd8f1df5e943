"""Benchmark: the variant pipeline's model stages on Ray and through DVC, against bare model loops.

    .venv/bin/python benchmarks/pipeline.py [--quick] [--repeat 2] [--workdir DIR]

Real-size architectures with random weights (no download), built once into --workdir:
Depth-Anything-V2-Small with its processor at --depth-size px (518 in the released model),
Grounding DINO tiny (Swin-T + BERT-base) at a shortest edge of --detector-size px (800), and
SAM2.1 hiera-tiny with a square input side of --sam-side px (1024). Sources are the HDF5 sample
(pipeline.samples.hdf5) with its wrist camera made camera-like (pipeline.samples.camera: static
texture and per-frame sensor noise), --episodes episodes, imported as `s2 import` does.

Side by side in one run, alternating and keeping the best of --repeat:
1. depth@ on Ray: `pipeline.stages.depth.build_depth` with the default executor (a local Ray
   instance started and shut down inside the timed region) against a bare loop of
   `DepthAnything.predict` on the same uint8 frames, pre-loaded, in the same batches (batch_size
   frames, never across an episode), on the actor's torch thread count. Whole stage: Ray
   start-up, actor and model load, store written. Steady state: from the first work item's result
   to the last, over the frames after the first item.
2. segment@ the same way: `build_masks` against `GroundingDino.detect` + `Sam2.segment`.
3. The thread trap: steady-state depth@ frames/s for ray.cpus_per_actor x threads_per_actor in
   {1, 2}^2 and the defaults, each with the thread counts seen inside the actor.
4. A real git + DVC repository (dvc.yaml, stages/, pipeline/ of this checkout, the models in
   weights/, one source, one variant): full `dvc repro`, then `s2 variant add v2 --from rice
   --prompt "cereal. bowl."`, then a timed `dvc repro` (only segment@v2 and assemble@v2 run),
   divided by the bare segmentation loop's time on the same frames.
5. The no-op `dvc repro` (best of 3) and the files in each store.

Every figure is printed with its definition; the ratios come LAST. The machine is shared, so
the load average is printed too. --quick is a smoke run of about two minutes.
"""

from __future__ import annotations

# ruff: noqa: E402  (the imports follow the sys.path fix below)
import sys
from pathlib import Path

# Run as a script, this file's folder is sys.path[0], where this file (pipeline.py) would hide
# the `pipeline` package, here and in Ray's workers, which inherit the driver's script folder
# only while it is on the driver's sys.path.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np
import torch

from pipeline.config import (
    DepthConfig,
    DepthStage,
    Hdf5SourceConfig,
    ModelsConfig,
    RayConfig,
    SegmentConfig,
    SegmentStage,
)
from pipeline.execution import Executor, Frames, Result, Run, Task, WorkItem
from pipeline.execution.ray_executor import RayExecutor
from pipeline.features.models.depth import DepthAnything
from pipeline.features.models.grounded_sam2 import GroundingDino, Sam2
from pipeline.features.models.loading import ROLES, SMOKE_MARKER, resolve, weights_sha256
from pipeline.features.models.tiny import marker, save_depth, save_detector, save_segmenter
from pipeline.prompt import Prompt
from pipeline.samples.camera import Camera
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources import import_source
from pipeline.stages.depth import build_depth
from pipeline.stages.segment import build_masks
from pipeline.store import Store

REPO = Path(__file__).resolve().parents[1]
CAMERA = "robot0_eye_in_hand_image"
PROMPT = "rice. bowl."
CPU = torch.device("cpu")


T0 = time.perf_counter()


def say(*parts: object) -> None:
    print(*parts, flush=True)


def step(text: str) -> None:
    say(f"[{time.perf_counter() - T0:5.0f} s] {text}")


# -- inputs ---------------------------------------------------------------------------------------


def sam2_config(side: int) -> Any:
    """SAM2.1 hiera-tiny (transformers' default Sam2Config) with a `side` x `side` input."""
    from transformers import Sam2Config

    d = Sam2Config().to_dict()
    vision = d["vision_config"]
    vision["backbone_config"]["image_size"] = [side, side]
    vision["backbone_feature_sizes"] = [[side // s, side // s] for s in (4, 8, 16)]
    d["prompt_encoder_config"]["image_size"] = side
    keys = ("vision_config", "prompt_encoder_config", "mask_decoder_config")
    return Sam2Config(**{k: d[k] for k in keys})


def build_models(workdir: Path, depth_size: int, sam_side: int) -> Path:
    """Real-size configs, random weights, under workdir (reused when already there)."""
    from transformers import DepthAnythingConfig, GroundingDinoConfig

    root = workdir / f"models-depth{depth_size}-sam{sam_side}"
    builders: dict[str, Callable[[Path], None]] = {
        # The detector's input size is `segment.detector_size`, applied when it is loaded.
        "detector": lambda p: save_detector(p, GroundingDinoConfig(), 800, 1333),
        "segmenter": lambda p: save_segmenter(p, sam2_config(sam_side)),
        "depth": lambda p: save_depth(p, DepthAnythingConfig(), depth_size),
    }
    for role, build in builders.items():
        out = root / role
        if (out / SMOKE_MARKER).is_file():
            continue
        t = time.perf_counter()
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        torch.manual_seed(0)
        build(out)
        (out / SMOKE_MARKER).write_text(marker(role, 0))  # type: ignore[arg-type]
        say(f"built the real-size {role} (random weights) in {time.perf_counter() - t:.1f} s")
    return root


def write_source(path: Path, episodes: int, frames: int, seed: int) -> Path:
    """The HDF5 sample with its wrist camera textured and noisy, as a real camera's frames are."""
    write_sample_hdf5(path, demos=episodes, frames=frames, seed=seed, force=True)
    with h5py.File(path, "r+") as f:
        for i, demo in enumerate(f["data"].values()):
            images = demo[f"obs/{CAMERA}"]
            camera = Camera(images.shape[1:3], seed * 1000 + i)
            images[...] = np.stack([camera(img) for img in images[...]])
    return path


def imported_store(work: Path, name: str, episodes: int, frames: int, seed: int) -> Path:
    h5 = write_source(work / f"{name}.hdf5", episodes, frames, seed)
    out = work / f"{name}.zarr"
    import_source(Hdf5SourceConfig(kind="hdf5", path=str(h5), cameras=[CAMERA]), out, force=True)
    return out


def episode_batches(store: Path, batch: int) -> tuple[int, list[np.ndarray]]:
    """The camera's frames, pre-loaded, cut as the stages cut them: batch_size frames, never
    across an episode."""
    s = Store(store, "imported")
    frames = s.read(CAMERA)
    out = []
    for i in range(s.n_episodes):
        sl = s.episode_slice(i)
        out += [frames[a : min(sl.stop, a + batch)] for a in range(sl.start, sl.stop, batch)]
    return len(frames), out


# -- the machine: shared, so wait for idle cores before each timed run ----------------------------


def cpu_busy(interval: float = 1.0) -> float:
    """The machine's busy fraction over `interval` seconds (/proc/stat; 0 where there is none)."""

    def snap() -> tuple[int, int]:
        values = [int(v) for v in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
        return sum(values), values[3] + values[4]  # all, idle + iowait

    try:
        total, idle = snap()
        time.sleep(interval)
        total2, idle2 = snap()
    except (OSError, ValueError, IndexError):
        return 0.0
    return 1 - (idle2 - idle) / max(1, total2 - total)


SETTLE = {"max_wait": 30.0, "busy": 0.35, "waited": 0.0}


def settle() -> None:
    """Wait, up to max_wait seconds, until the others leave the cores mostly idle: two torch
    threads run several times slower while another process holds a core."""
    start = time.perf_counter()
    while time.perf_counter() - start < SETTLE["max_wait"] and cpu_busy() > SETTLE["busy"]:
        pass
    SETTLE["waited"] += time.perf_counter() - start


def timed(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


@contextlib.contextmanager
def environ(extra: dict[str, str | None]) -> Iterator[None]:
    """Variables (None: unset) for this process and what it starts: a local Ray instance's
    workers inherit them."""
    old = {k: os.environ.get(k) for k in extra}
    for k, v in extra.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# -- timing the stages on Ray ---------------------------------------------------------------------

PROBE = ("_probe_torch_threads", "_probe_omp_num_threads", "_probe_omp_passive")


@dataclass(frozen=True)
class Probed:
    """The stage's own task, its results tagged with the threads seen where it runs."""

    inner: Task

    @property
    def batch(self) -> int:
        return self.inner.batch

    @property
    def store(self) -> str:
        return self.inner.store

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.inner.cameras

    @property
    def whole_episodes(self) -> bool:
        return self.inner.whole_episodes

    def open(self) -> Run:
        run = self.inner.open()

        def probed(item: WorkItem, given: Frames | None = None) -> Result:
            out = dict(run(item, given))
            omp = os.environ.get("OMP_NUM_THREADS", "")
            passive = os.environ.get("OMP_WAIT_POLICY", "").lower() == "passive"
            out[PROBE[0]] = np.array([torch.get_num_threads()])
            out[PROBE[1]] = np.array([int(omp) if omp.isdigit() else -1])
            out[PROBE[2]] = np.array([int(passive)])
            return out

        return probed


class TimedExecutor:
    """Passes a map through, noting when each result reaches the driver, and takes the thread
    tags off the results before the stage sees them."""

    def __init__(self, inner: Executor) -> None:
        self.inner = inner
        self.times: list[float] = []
        self.items: list[WorkItem] = []
        self.threads: tuple[int, ...] = ()

    def map(self, task: Task, items: Sequence[WorkItem]) -> Iterator[Result]:
        self.items = list(items)
        for result in self.inner.map(Probed(task), items):
            self.times.append(time.perf_counter())
            self.threads = tuple(int(np.asarray(result.pop(k)).reshape(-1)[0]) for k in PROBE)
            yield result


@dataclass
class StageRun:
    frames: int
    whole: float  # ray.init to the store committed and Ray shut down
    ray_start: float  # ray.init
    first: float  # the start to the first result
    steady: float  # the first result to the next-to-last
    steady_frames: int  # the frames of the items between the first and the last
    items: int
    threads: tuple[int, ...]  # torch threads, OMP_NUM_THREADS (-1: unset), passive wait (0/1)

    @property
    def whole_fps(self) -> float:
        return self.frames / self.whole

    @property
    def steady_fps(self) -> float:
        return self.steady_frames / self.steady

    @property
    def startup(self) -> float:
        """Actor start and model load: the first result, less ray.init and two items of steady
        time (the first item's work, and the one-item lag of its delivery)."""
        return self.first - self.ray_start - 2 * self.steady / (self.items - 2)


def ray_stage(ray: RayConfig, build: Callable[[Executor], object]) -> StageRun:
    """A stage as its default executor runs it (`executor_for` enters RayExecutor(ray) and
    shuts it down), the executor wrapped so that the results' arrival is timed.

    Steady state runs from the first result to the next-to-last: Ray Data hands each result
    to the driver only once the next is ready (`iter_batches` prefetches one), except the last,
    so both ends of that span carry the same lag."""
    settle()
    t0 = time.perf_counter()
    with RayExecutor(ray) as ex:
        t_ray = time.perf_counter()
        timed_ex = TimedExecutor(ex)
        build(timed_ex)
    t1 = time.perf_counter()
    times, items = timed_ex.times, timed_ex.items
    if len(items) < 3:
        sys.exit("a steady state needs at least 3 work items: use more episodes")
    return StageRun(
        frames=sum(i.frames for i in items),
        whole=t1 - t0,
        ray_start=t_ray - t0,
        first=times[0] - t0,
        steady=times[-2] - times[0],
        steady_frames=sum(i.frames for i in items[1:-1]),
        items=len(items),
        threads=timed_ex.threads,
    )


def depth_stage(store: Path, cfg: DepthStage) -> Callable[[], StageRun]:
    out = store.with_name(f"{store.stem}-depth.zarr")
    return lambda: ray_stage(
        cfg.ray, lambda ex: build_depth(cfg, store, out, executor=ex, force=True)
    )


def segment_stage(store: Path, cfg: SegmentStage) -> Callable[[], StageRun]:
    out = store.with_name(f"{store.stem}-mask.zarr")
    return lambda: ray_stage(
        cfg.ray, lambda ex: build_masks(cfg, store, out, executor=ex, force=True)
    )


# -- the bare loops -------------------------------------------------------------------------------


class BareDepth:
    """The depth model alone: `DepthAnything.predict` on uint8 batches (its processor, the
    forward pass, the resize to the frame)."""

    def __init__(self, models: Path) -> None:
        self.model = DepthAnything(resolve(ModelsConfig(dir=str(models)), "depth"), CPU)

    def __call__(self, batches: list[np.ndarray]) -> None:
        for b in batches:
            self.model.predict(b)


class BareSegment:
    """The two models alone: `GroundingDino.detect`, then `Sam2.segment` on its boxes."""

    def __init__(self, models: Path, cfg: SegmentConfig) -> None:
        self.cfg = cfg
        mc = ModelsConfig(dir=str(models))
        self.dino = GroundingDino(resolve(mc, "detector"), CPU, cfg.detector_size)
        self.sam = Sam2(resolve(mc, "segmenter"), CPU)
        self.prompt = Prompt.parse(PROMPT)

    def __call__(self, batches: list[np.ndarray]) -> None:
        c = self.cfg
        for b in batches:
            dets = self.dino.detect(
                b, self.prompt, c.box_threshold, c.text_threshold, c.max_detections
            )
            self.sam.segment(b, [d.boxes for d in dets])


def bare_worker(kind: str, store: str, models: str, spec: str) -> None:
    """`--bare`: one timed bare loop in this fresh process; prints JSON seconds and load time."""
    quiet()
    cfg = json.loads(spec)
    SETTLE["max_wait"] = cfg["max_wait"]
    torch.set_num_threads(cfg["threads"])
    t = time.perf_counter()
    if kind == "depth":
        loop: Callable[[list[np.ndarray]], None] = BareDepth(Path(models))
    else:
        loop = BareSegment(Path(models), SegmentConfig(**cfg["segment"]))
    load = time.perf_counter() - t
    _, batches = episode_batches(Path(store), cfg["batch"])
    loop(batches[:1])  # warm-up
    settle()
    print(json.dumps({"seconds": timed(lambda: loop(batches)), "load": load}))


# Bare loops run in fresh processes, once with OpenMP's default (active, spinning) waiting and
# once with passive waiting: while other processes hold the cores, spinning threads take turns
# from the one doing the work (measured here: 2 threads in a main thread 3-4x slower than one);
# the best of the two is the reference.
WAIT_POLICIES: dict[str, str | None] = {"default": None, "PASSIVE": "PASSIVE"}


@dataclass
class Bare:
    """Runs the bare loop of `kind` on `store` in a subprocess, per OpenMP wait policy."""

    kind: str
    store: Path
    models: Path
    spec: dict[str, Any]
    runs: dict[str, list[float]] = field(default_factory=dict)
    load: float = float("inf")  # the models' load time, best (not part of the timed loop)

    def once(self, policy: str) -> float:
        cmd = [sys.executable, __file__, "--bare", self.kind, str(self.store), str(self.models)]
        with environ({"OMP_WAIT_POLICY": WAIT_POLICIES[policy]}):
            _, out = run([*cmd, json.dumps(self.spec)], REPO)
        got = json.loads(out.strip().splitlines()[-1])
        self.runs.setdefault(policy, []).append(got["seconds"])
        self.load = min(self.load, got["load"])
        say(f"  bare loop ({policy} OpenMP waiting) {got['seconds']:.1f} s")
        return float(got["seconds"])

    def __call__(self, order: int = 0) -> float:
        """Both policies, in an order that alternates with `order`; the best seconds."""
        policies = list(WAIT_POLICIES)
        return min(self.once(p) for p in (policies if order % 2 == 0 else policies[::-1]))

    @property
    def best(self) -> float:
        return min(min(v) for v in self.runs.values())

    def text(self) -> str:
        return "; ".join(f"{k} OpenMP waiting {secs(v)}" for k, v in self.runs.items())


@dataclass
class Pair:
    """A bare loop and the stage's runs on the same frames."""

    frames: int
    bare: Bare
    stages: list[StageRun] = field(default_factory=list)

    @property
    def bare_fps(self) -> float:
        return self.frames / self.bare.best

    @property
    def stage(self) -> StageRun:
        """The best whole stage, with the best steady state of all runs (noise only slows)."""
        whole = min(self.stages, key=lambda r: r.whole)
        steady = max(self.stages, key=lambda r: r.steady_fps)
        return dataclasses.replace(whole, steady=steady.steady, steady_frames=steady.steady_frames)


def alternate(pair: Pair, stage: Callable[[], StageRun], n: int) -> Pair:
    """bare, stage; stage, bare; ...: the order swapped each round."""
    for r in range(n):
        for which in ("bare", "stage") if r % 2 == 0 else ("stage", "bare"):
            if which == "bare":
                pair.bare(r)
            else:
                pair.stages.append(stage())
                got = pair.stages[-1]
                say(f"  Ray stage {got.whole:.1f} s, steady {got.steady_fps:.2f} frames/s")
    return pair


# -- 3: cpus and threads per actor ----------------------------------------------------------------


@dataclass
class SweepRow:
    label: str
    ray: RayConfig
    env: dict[str, str | None] = field(default_factory=dict)
    runs: list[StageRun] = field(default_factory=list)

    @property
    def steady_fps(self) -> float:
        return max(r.steady_fps for r in self.runs)


def sweep_rows(defaults: RayConfig) -> list[SweepRow]:
    """cpus_per_actor x threads_per_actor in {1, 2}^2, the defaults (one of those here unless
    the node has other than 2 cores), and the defaults with OpenMP's passive waiting."""
    default_threads = RayExecutor(defaults).threads()
    rows = [SweepRow("defaults", defaults)]
    for cpus in (1.0, 2.0):
        for threads in (1, 2):
            if (cpus, threads) == (defaults.cpus_per_actor, default_threads):
                rows[0].label = f"defaults (= cpus {cpus:g}, threads {threads})"
                continue
            ray = dataclasses.replace(defaults, cpus_per_actor=cpus, threads_per_actor=threads)
            rows.append(SweepRow(f"cpus {cpus:g}, threads {threads}", ray))
    rows.append(
        SweepRow("defaults, OMP_WAIT_POLICY=PASSIVE", defaults, {"OMP_WAIT_POLICY": "PASSIVE"})
    )
    return rows


def sweep(store: Path, cfg: DepthStage, rounds: int) -> list[SweepRow]:
    rows = sweep_rows(cfg.ray)
    for r in range(rounds):
        for row in rows if r % 2 == 0 else rows[::-1]:
            with environ(row.env):
                row.runs.append(depth_stage(store, dataclasses.replace(cfg, ray=row.ray))())
            say(f"  {row.label:<34} steady {row.runs[-1].steady_fps:6.2f} frames/s")
    return rows


# -- 4, 5: DVC ------------------------------------------------------------------------------------


def run(cmd: Sequence[str], cwd: Path) -> tuple[float, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.pop("RAY_ADDRESS", None)  # a local Ray instance per stage, as by default
    t = time.perf_counter()
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    took = time.perf_counter() - t
    if res.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed in {cwd}:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
    return took, res.stdout


def dvc(repo: Path, *args: str) -> tuple[float, str]:
    return run([sys.executable, "-m", "dvc", *args], repo)


def s2(repo: Path, *args: str) -> tuple[float, str]:
    script = Path(sys.executable).parent / "s2"
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "pipeline.cli"]
    return run([*cmd, *args], repo)


def ran(stdout: str) -> set[str]:
    return set(re.findall(r"Running stage '([^']+)'", stdout))


def link_tree(src: Path, dst: Path) -> None:
    """A copy of the model folders: hard links where the file system allows."""
    for p in src.rglob("*"):
        target = dst / p.relative_to(src)
        if p.is_dir():
            target.mkdir(parents=True, exist_ok=True)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(p, target)
        except OSError:
            shutil.copy2(p, target)


def params_text(depth: DepthConfig, seg: SegmentConfig) -> str:
    import yaml

    models: dict[str, Any] = {"dir": "weights"}
    models |= {r: dataclasses.asdict(getattr(ModelsConfig(), r)) for r in ROLES}
    source = {"kind": "hdf5", "path": "data/raw/bench.hdf5", "cameras": [CAMERA]}
    keys = ("box_threshold", "text_threshold", "max_detections", "detector_size", "batch_size")
    sections = {
        "models": models,
        "sources": {"bench": source},
        "depth": {k: getattr(depth, k) for k in ("normalize", "batch_size", "device")},
        "segment": {k: getattr(seg, k) for k in (*keys, "device")},
        "variants": {"rice": {"source": "bench", "prompt": PROMPT}},
        "ray": {"actors": 1},
        "experiments": {},  # no train@ / evaluate@ here
        "exports": {},  # nor export@
    }
    text = yaml.safe_dump(sections, default_flow_style=None, sort_keys=False, width=100)
    return "# benchmarks/pipeline.py: real-size models with random weights in weights/\n" + text


def make_repo(work: Path, h5: Path, models: Path, depth: DepthConfig, seg: SegmentConfig) -> Path:
    """A git + DVC repository as tests/stages/test_pipeline.py builds one, with these models."""
    root = work / "repo"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir()
    shutil.copy(REPO / "dvc.yaml", root / "dvc.yaml")
    for name in ("stages", "pipeline"):
        shutil.copytree(REPO / name, root / name, ignore=shutil.ignore_patterns("__pycache__"))
    (root / "data/raw").mkdir(parents=True)
    shutil.copy(h5, root / "data/raw/bench.hdf5")
    link_tree(models, root / "weights")
    (root / "params.yaml").write_text(params_text(depth, seg))
    for cmd in (
        ["git", "init", "-q"],
        ["git", "config", "user.email", "bench@example.com"],
        ["git", "config", "user.name", "bench"],
    ):
        run(cmd, root)
    dvc(root, "init", "-q")
    dvc(root, "config", "core.analytics", "false")
    return root


def files(path: Path) -> int:
    return sum(1 for p in path.rglob("*") if p.is_file())


@dataclass
class DvcResult:
    full: float = 0.0
    full_ran: set[str] = field(default_factory=set)
    add: float = 0.0
    variant: list[float] = field(default_factory=list)  # dvc repro after `s2 variant add`
    variant_ran: list[set[str]] = field(default_factory=list)
    noop: list[float] = field(default_factory=list)
    stores: dict[str, int] = field(default_factory=dict)


PROMPTS = ("cereal. bowl.", "spoon. bowl.", "cereal. spoon.")


def bench_dvc(repo: Path, bare: Bare, rounds: int) -> DvcResult:
    step("  dvc repro (everything) ...")
    res = DvcResult()
    res.full, out = dvc(repo, "repro")
    res.full_ran = ran(out)
    for r in range(rounds):
        name = f"v{r + 2}"
        if r % 2:
            bare(r)
        add, _ = s2(repo, "variant", "add", name, "--from", "rice", "--prompt", PROMPTS[r % 3])
        res.add = res.add or add
        settle()
        took, out = dvc(repo, "repro")
        res.variant.append(took)
        res.variant_ran.append(ran(out))
        say(f"  s2 variant add {name}, dvc repro: {took:.1f} s, ran {sorted(ran(out))}")
        if r % 2 == 0:
            bare(r)
    for _ in range(3):
        settle()
        took, out = dvc(repo, "repro")
        res.noop.append(took)
        if ran(out):
            sys.exit(f"a second dvc repro ran {sorted(ran(out))}; expected nothing")
    last = f"v{rounds + 1}"
    res.stores = {
        "imported": files(repo / "data/imported/bench.zarr"),
        "depth": files(repo / "data/features/bench/depth.zarr"),
        f"mask ({last})": files(repo / f"data/features/{last}/mask.zarr"),
        f"dataset ({last})": files(repo / f"data/datasets/{last}.zarr"),
    }
    return res


def fixed_costs(models: Path, segment: Pair, noop: float) -> dict[str, float]:
    """What every segment@ run pays besides its model time, measured apart, for scale."""
    code = (
        "import torch, transformers, ray.data, pipeline.stages.segment, "
        "pipeline.execution.ray_executor"
    )
    weights = [models / r for r in ("detector", "segmenter")]
    return {
        "a stage process's imports (torch, transformers, ray, pipeline), best of 2": min(
            run([sys.executable, "-c", code], REPO)[0] for _ in range(2)
        ),
        "ray.init (best of 2.)": min(r.ray_start for r in segment.stages),
        "actor start and model load in the actor (best of 2.)": min(
            r.startup for r in segment.stages
        ),
        "detector + segmenter load, in a bare-loop process (best)": segment.bare.load,
        "sha256 of their weights (the driver's provenance; page cache warm)": timed(
            lambda: [weights_sha256(w) for w in weights]
        ),
        "no-op dvc repro (DVC's own checks, best)": noop,
    }


# -- the report -----------------------------------------------------------------------------------


def secs(values: Sequence[float]) -> str:
    return ", ".join(f"{v:.1f}" for v in values) + " s"


def threads_text(threads: tuple[int, ...]) -> str:
    torch_threads, omp, passive = threads
    return f"{torch_threads} torch threads, OMP_NUM_THREADS {'unset' if omp < 0 else omp}" + (
        ", OMP_WAIT_POLICY=PASSIVE" if passive else ""
    )


def print_pair(title: str, what: str, bare_what: str, pair: Pair) -> None:
    s = pair.stage
    say(f"\n{title}\n  {what}")
    say(f"  bare loop ({bare_what}), in fresh processes: {pair.bare.text()}")
    say(f"    best {pair.bare.best:.1f} s = {pair.bare_fps:.2f} frames/s")
    say(
        "  Ray stage, whole (ray.init to the store committed and Ray shut down): runs "
        f"{secs([r.whole for r in pair.stages])}; best {s.whole_fps:.2f} frames/s"
    )
    say(
        f"    in the best: ray.init {s.ray_start:.1f} s, first result {s.first:.1f} s after the "
        f"start, actor start + model load about {s.startup:.1f} s (first result - ray.init - "
        "two items of steady time: the first item's work and the one-item lag of its delivery)"
    )
    say(
        f"  Ray stage, steady state (first result to the next-to-last, over the {s.steady_frames} "
        f"frames in between): runs {secs([r.steady for r in pair.stages])}; best "
        f"{s.steady_fps:.2f} frames/s"
    )
    say(f"  inside the actor: {threads_text(s.threads)}")


def print_sweep(rows: list[SweepRow]) -> None:
    d = rows[0].ray
    say(f"\n3. Threads in the actor: depth@ steady-state frames/s, best of {len(rows[0].runs)}")
    say(
        f"  the defaults: actors {d.actors}, cpus_per_actor {d.cpus_per_actor:g}, "
        f"threads_per_actor {d.threads_per_actor} -> {RayExecutor(d).threads()} torch threads "
        f"(os.cpu_count() {os.cpu_count()} // {d.actors} actor(s), counted in the driver)"
    )
    for row in rows:
        say(f"  {row.label:<42} {row.steady_fps:6.2f}   runs {secs([r.steady for r in row.runs])}")
        say(f"    in the actor: {threads_text(row.runs[-1].threads)}")


def print_dvc(res: DvcResult, bare: Bare, frames: int, fixed: dict[str, float]) -> None:
    say("\n4. dvc repro after `s2 variant add` (a real git + DVC repository, local Ray per stage)")
    say(f"  full dvc repro (first): {res.full:.1f} s, ran {sorted(res.full_ran)}")
    say(f"  s2 variant add: {res.add:.1f} s")
    say(
        f"  dvc repro after it: runs {secs(res.variant)}, "
        f"ran {[sorted(r) for r in res.variant_ran]}"
    )
    say(f"  bare segmentation loop, same {frames} frames, all runs of 2. and 4.: {bare.text()}")
    say(f"  best bare segmentation loop: {bare.best:.1f} s")
    say(f"  overhead: best repro - best bare = {min(res.variant) - bare.best:.1f} s; for scale:")
    for name, value in fixed.items():
        say(f"    {name}: {value:.1f} s")
    say("\n5. no-op dvc repro, and files per store (after 4.)")
    say(f"  no-op dvc repro: runs {secs(res.noop)}")
    say("  files: " + ", ".join(f"{k} {v}" for k, v in res.stores.items()))


def goal(value: float, target: float, at_least: bool) -> str:
    met = value >= target if at_least else value <= target
    return f"(goal {'>=' if at_least else '<='} {target:g}: {'met' if met else 'NOT met'})"


def print_ratios(depth: Pair, seg: Pair, rows: list[SweepRow], res: DvcResult) -> None:
    say("\nratios (Ray frames/s over the bare loop's; best runs as above):")
    for name, pair in (("depth@", depth), ("segment@", seg)):
        s = pair.stage
        for kind, fps in (("whole stage ", s.whole_fps), ("steady state", s.steady_fps)):
            r = fps / pair.bare_fps
            say(f"  {name:<9} on Ray / bare loop, {kind}: {r:6.3f} {goal(r, 0.85, True)}")
    for row in rows[1:]:
        r = row.steady_fps / rows[0].steady_fps
        say(f"  depth@ steady, {row.label} / defaults: {r:6.3f}")
    r = min(res.variant) / seg.bare.best
    say(f"  dvc repro after s2 variant add / bare segmentation: {r:6.3f} {goal(r, 1.2, False)}")
    say(f"  no-op dvc repro, seconds: {min(res.noop):6.2f} {goal(min(res.noop), 2, False)}")


# -- main -----------------------------------------------------------------------------------------


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add = ap.add_argument
    add("--quick", action="store_true", help="a smoke run: 4 short episodes, one round")
    add("--episodes", type=int, default=20, help="episodes per source (20)")
    add("--depth-frames", type=int, default=12, help="frames per episode for depth (12)")
    add("--segment-frames", type=int, default=3, help="frames per episode for masks (3)")
    add("--depth-size", type=int, default=196, help="depth processor side, px (196)")
    add("--detector-size", type=int, default=256, help="detector shortest edge, px (256)")
    add("--sam-side", type=int, default=512, help="SAM2 input side, px (512)")
    add("--boxes", type=int, default=4, help="segment.max_detections (4)")
    add("--repeat", type=int, default=2, help="alternated rounds of 1. and 2. (2)")
    add("--sweep-rounds", type=int, default=1, help="rounds of 3. (1)")
    add("--dvc-rounds", type=int, default=1, help="variants added and reproduced in 4. (1)")
    add("--max-wait", type=float, default=30.0, help="s to wait for idle cores per run (30)")
    add(
        "--workdir",
        type=Path,
        default=Path(tempfile.gettempdir()) / "s2-bench-pipeline",
        help="models (kept, reused), sources and the repository (removed unless --keep)",
    )
    add("--keep", action="store_true", help="keep the sources, stores and repository")
    add("--bare", nargs=4, help=argparse.SUPPRESS)  # KIND STORE MODELS JSON: one bare loop
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.depth_frames, args.segment_frames = 4, 8, 1
        args.repeat = args.sweep_rounds = args.dvc_rounds = 1
    return args


def quiet() -> None:
    """The stages' smoke-model warnings are said once, here; transformers' bars are off."""
    import transformers

    transformers.utils.logging.disable_progress_bar()
    transformers.utils.logging.set_verbosity_error()
    logging.getLogger("pipeline").setLevel(logging.ERROR)


@dataclass
class Setup:
    models: Path
    data: Path
    depth: DepthStage
    segment: SegmentStage
    threads: int  # the actor's default torch threads, used by the bare loops too


def setup(args: argparse.Namespace) -> Setup:
    args.workdir.mkdir(parents=True, exist_ok=True)
    models = build_models(args.workdir, args.depth_size, args.sam_side)
    say("NOTE: random weights in the real architectures: the masks and depth mean nothing")
    ray = RayConfig()  # the stages' defaults
    mc = ModelsConfig(dir=str(models))
    seg = SegmentConfig(
        box_threshold=0.0,
        max_detections=args.boxes,
        detector_size=args.detector_size,
        batch_size=min(SegmentConfig().batch_size, args.segment_frames),
        device="cpu",
    )
    data = args.workdir / "data"
    shutil.rmtree(data, ignore_errors=True)
    data.mkdir()
    return Setup(
        models,
        data,
        DepthStage(DepthConfig(device="cpu"), mc, ray),
        SegmentStage("rice", PROMPT, None, seg, mc, ray),
        RayExecutor(ray).threads(),
    )


def main() -> None:
    args = parse_args()
    if args.bare:
        bare_worker(*args.bare)
        return
    quiet()
    SETTLE["max_wait"] = args.max_wait
    start, load = time.perf_counter(), os.getloadavg()[0]
    st = setup(args)
    step("writing and importing the sources ...")
    depth_store = imported_store(st.data, "depth-source", args.episodes, args.depth_frames, 1)
    seg_store = imported_store(st.data, "segment-source", args.episodes, args.segment_frames, 2)

    step("1. depth@ on Ray and the bare loop ...")
    spec = {"threads": st.threads, "max_wait": args.max_wait}
    batch = st.depth.depth.batch_size
    bare = Bare("depth", depth_store, st.models, {**spec, "batch": batch})
    depth = alternate(
        Pair(args.episodes * args.depth_frames, bare),
        depth_stage(depth_store, st.depth),
        args.repeat,
    )
    step("2. segment@ on Ray and the bare loop ...")
    seg = st.segment.segment
    bare = Bare(
        "segment",
        seg_store,
        st.models,
        {**spec, "batch": seg.batch_size, "segment": dataclasses.asdict(seg)},
    )
    segment = alternate(
        Pair(args.episodes * args.segment_frames, bare),
        segment_stage(seg_store, st.segment),
        args.repeat,
    )
    step("3. cpus and threads per actor ...")
    rows = sweep(depth_store, st.depth, args.sweep_rounds)
    step("4. dvc repro after s2 variant add ...")
    h5 = st.data / "segment-source.hdf5"
    repo = make_repo(args.workdir, h5, st.models, st.depth.depth, seg)
    res = bench_dvc(repo, segment.bare, args.dvc_rounds)
    fixed = fixed_costs(st.models, segment, min(res.noop))
    if not args.keep:
        shutil.rmtree(st.data, ignore_errors=True)
        shutil.rmtree(repo, ignore_errors=True)

    say(
        f"\nsetup: {args.episodes} episodes a source, one 128x128 camera-like camera; CPU; "
        f"{st.threads} torch threads in the bare loops (the actor's default); best of "
        f"{args.repeat} alternated rounds; load average {load:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end (2 cores, shared); {time.perf_counter() - start:.0f}"
        f" s in all, {SETTLE['waited']:.0f} s of it waiting for idle cores before timed runs"
    )
    print_pair(
        "1. depth@<source> on Ray vs a bare loop of the model",
        f"{depth.frames} frames in {args.episodes} episodes; Depth-Anything-V2-Small, processor "
        f"at {args.depth_size} px; batch_size {st.depth.depth.batch_size}",
        "DepthAnything.predict on pre-loaded uint8 batches, cut as the stage cuts them",
        depth,
    )
    print_pair(
        "2. segment@<variant> on Ray vs a bare loop of the models",
        f"{segment.frames} frames in {args.episodes} episodes; Grounding DINO tiny at "
        f"{args.detector_size} px, SAM2.1 hiera-tiny at {args.sam_side} px; box_threshold 0, "
        f"{args.boxes} boxes a frame; batch_size {st.segment.segment.batch_size}",
        "GroundingDino.detect + Sam2.segment on pre-loaded uint8 batches",
        segment,
    )
    print_sweep(rows)
    print_dvc(res, segment.bare, segment.frames, fixed)
    print_ratios(depth, segment, rows, res)


if __name__ == "__main__":
    main()
