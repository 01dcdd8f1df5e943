"""Benchmark and check: `s2 export --to lerobot` against lerobot itself (run through
benchmarks/export.py's `--check lerobot` / `--speed lerobot`, or directly).

    .venv/bin/python benchmarks/export.py --check lerobot [--size 128] [--demos 4] [--frames 40]
    .venv/bin/python benchmarks/export.py --speed lerobot [--size 128] [--demos 4] [--frames 40]

Builds a dataset the way the pipeline does (the sample HDF5 scene, imported, ground-truth depth
and masks, assembled), exports it, and writes the arrays it exported (state, action, each
camera's mask, depth and source RGB) to an .npz. Then, in lerobot's own environment
(`scripts/lerobot_env.sh` builds `.venv-lerobot`; `--python` names another interpreter):

- `--check lerobot`: `LeRobotDataset` loads the export; every frame's state, action, mask and
  depth must equal what was exported, RGB is reported as PSNR against the source frames, and
  lerobot's `compute_episode_stats` / `aggregate_stats` must give meta/stats.json's numeric
  statistics (scripts/lerobot_check.py `load`);
- `--speed lerobot`: the same frames written by lerobot's `create` / `add_frame` /
  `save_episode` (`write`), timed against `export_lerobot` (best of --repeat each). The goal is
  an export at least 0.8x as fast as lerobot's writer.

Prints one JSON report; exits 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline import schema  # noqa: E402
from pipeline.config import AssembleStage, depth_stage, parse_params, segment_stage  # noqa: E402
from pipeline.exports.lerobot import export_lerobot  # noqa: E402
from pipeline.samples.hdf5 import write_sample_hdf5  # noqa: E402
from pipeline.sources.hdf5 import import_hdf5  # noqa: E402
from pipeline.stages.assemble import build_dataset  # noqa: E402
from pipeline.stages.depth import build_depth  # noqa: E402
from pipeline.stages.segment import build_masks  # noqa: E402
from pipeline.store import Store  # noqa: E402

FPS = 20
CHECK = REPO / "scripts" / "lerobot_check.py"


def build(root: Path, size: int, demos: int, frames: int) -> Path:
    from pipeline.config import parse_section
    from pipeline.config.sections import Hdf5SourceConfig

    raw = write_sample_hdf5(root / "s.hdf5", demos=demos, seed=3, frames=frames, size=size)
    imported = root / "s.zarr"
    import_hdf5(parse_section(Hdf5SourceConfig, {"kind": "hdf5", "path": str(raw)}, "x"), imported)
    params = parse_params(
        {
            "sources": {"s": {"kind": "hdf5", "path": str(raw)}},
            "variants": {"v": {"source": "s", "prompt": "rice. bowl."}},
            "ray": {"enabled": False},
            "depth": {"method": "ground_truth"},
            "segment": {"method": "ground_truth"},
        }
    )
    build_depth(depth_stage(params), imported, root / "d.zarr")
    build_masks(segment_stage(params, "v"), imported, root / "m.zarr")
    cfg = AssembleStage("v", "rice. bowl.", None)
    build_dataset(cfg, imported, root / "d.zarr", root / "m.zarr", root / "ds.zarr")
    return root / "ds.zarr"


def expected(dataset: Path, out: Path) -> None:
    """The arrays the export carries, as lerobot should return them."""
    ds = Store(dataset, "dataset")
    src = Store(ds.input_path("imported") or "", "imported")
    cams = [str(c) for c in ds.attrs["cameras"]]
    lowdim = [k for k in ds.attrs["lowdim"] if k != "action"]
    arrays: dict[str, np.ndarray] = {
        "cameras": np.array([schema.camera_base(c) for c in cams]),
        "lengths": np.diff(np.concatenate([[0], ds.episode_ends])),
        "tasks": np.array(ds.meta_strings(schema.EPISODE_INSTRUCTION)),
        "action": ds.read("data/action").astype(np.float32),
        "observation.state": np.concatenate(
            [ds.read(f"data/{k}").reshape(ds.n_frames, -1).astype(np.float32) for k in lowdim], 1
        ),
    }
    for cam in cams:
        base = schema.camera_base(cam)
        z = ds.read(f"data/{schema.spatial_semantic_key(cam)}").astype(np.float32)
        arrays[f"{base}_mask"] = np.rint(z[:, 0] * 255).astype(np.uint8)
        arrays[f"{base}_depth"] = z[:, 1]
        arrays[f"{base}_rgb"] = src.read(f"data/{cam}")
    np.savez(out, allow_pickle=False, **arrays)


def lerobot(python: str, *args: str | Path) -> dict[str, Any]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    run = subprocess.run(
        [python, str(CHECK), *map(str, args)], capture_output=True, text=True, env=env
    )
    if run.returncode:
        raise SystemExit(f"lerobot's side failed:\n{run.stderr[-3000:]}")
    result: dict[str, Any] = json.loads(run.stdout.strip().splitlines()[-1])
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--check", choices=["lerobot"])
    p.add_argument("--speed", choices=["lerobot"])
    p.add_argument("--python", default=str(REPO / ".venv-lerobot" / "bin" / "python"))
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--demos", type=int, default=4)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--repeat", type=int, default=2)
    args = p.parse_args()
    if not (args.check or args.speed):
        p.error("give --check lerobot or --speed lerobot")
    if not Path(args.python).exists():
        raise SystemExit(
            f"{args.python}: no lerobot environment; build it with scripts/lerobot_env.sh"
        )
    report: dict[str, Any] = {"size": args.size, "demos": args.demos, "frames": args.frames}
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        dataset = build(root, args.size, args.demos, args.frames)
        export = root / "export"
        ours = []
        for i in range(args.repeat):
            start = time.perf_counter()
            export_lerobot(dataset, export, force=i > 0, fps=FPS)
            ours.append(time.perf_counter() - start)
        expected(dataset, root / "expected.npz")
        if args.check:
            check = lerobot(args.python, "load", export, root / "expected.npz")
            report["check"] = check
            ok = all(check["exact"].values()) and check["frames"] == args.demos * args.frames
            ok = ok and check["stats_max_abs_diff"] < 1e-4
        if args.speed:
            theirs = []
            for i in range(args.repeat):
                result = lerobot(
                    args.python, "write", root / "expected.npz", root / f"theirs{i}", str(FPS)
                )
                theirs.append(result["seconds"])
            report["speed"] = {
                "export_lerobot_s": min(ours),
                "lerobot_save_episode_s": min(theirs),
                "ratio": min(theirs) / min(ours),  # >= 0.8: the goal
            }
    report["ok"] = ok
    print(json.dumps(report, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
