"""Benchmark: `s2 export` wall time against each anchor's own writer on the same frames.

    .venv/bin/python benchmarks/export.py [--demos 8] [--frames 100] [--size 128] [--workdir DIR]
    .venv/bin/python benchmarks/export.py --check lerobot | --speed lerobot [...]

`--check lerobot` / `--speed lerobot`: LeRobot's own loader and writer, in their environment
(benchmarks/export_lerobot.py, which these options run; see its docstring).

Builds a dataset of the synthetic scene (three cameras, ground-truth features: no models), then
times, best of `--repeat`:

- diffusion-policy: `export_diffusion_policy` (the dataset and its imported store read, the
  channels moved last, zarr 2 written through zarr-python 3) against zarr 2.18 itself
  (.venv-zarr2, scripts/export_envs.sh) writing the same arrays, already in memory and in the
  export's layout, with the same chunks and Blosc compressor: `zarr.group(DirectoryStore)` and
  one `create_dataset(data=...)` per key, diffusion_policy's own conversion scripts' way.
- robomimic: `export_robomimic` against a plain h5py write of the same arrays per demo.
- the read alone: every episode of the dataset and its imported store, as the exports read
  them (what the anchors are not charged for).

Ratios are printed last, anchor time / export time (1.0: as fast). The goal (>= 0.8) is for
the anchor as a user would run it on these frames: the dataset read with `pipeline.store`, then
the anchor's writer. The export reads the next episode on a thread while it writes one, so its
time is not the sum of the two; the anchor's writer alone, given the frames in memory and in
the export's layout, is printed too.
"""

from __future__ import annotations

# ruff: noqa: E402  (the imports follow the sys.path fix below: benchmarks/pipeline.py)
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))  # tests.exports, for the dataset builder

import argparse
import json
import subprocess
import tempfile
import time
from collections.abc import Callable

import h5py
import numpy as np

from pipeline.exports.common import open_dataset
from pipeline.exports.diffusion_policy import VECTOR_CHUNK_ROWS, export_diffusion_policy
from pipeline.exports.robomimic import export_robomimic
from tests.exports.conftest import build_gt_dataset

REPO = Path(__file__).resolve().parents[1]

ZARR2_WRITER = """
import sys, time, shutil, numpy as np, numcodecs, zarr
src, out, repeat, vec_rows = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
with np.load(src, allow_pickle=False) as z:
    arrays = {k: z[k] for k in z.files}
best, cpu = float("inf"), float("inf")
for _ in range(repeat):
    shutil.rmtree(out, ignore_errors=True)
    t, c = time.perf_counter(), time.process_time()
    root = zarr.group(zarr.DirectoryStore(out))
    data, meta = root.create_group("data"), root.create_group("meta")
    cpr = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    for k, v in arrays.items():
        if k == "episode_ends":
            meta.create_dataset(k, data=v, chunks=v.shape, compressor=None)
        else:
            rows = 1 if v.ndim == 4 else min(vec_rows, len(v))
            data.create_dataset(k, data=v, chunks=(rows, *v.shape[1:]), compressor=cpr)
    best, cpu = min(best, time.perf_counter() - t), min(cpu, time.process_time() - c)
print(best, cpu)
"""


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    """Wall and CPU seconds (every thread of this process) of one call."""
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def in_memory(dataset: Path) -> tuple[dict[str, np.ndarray], list[dict[str, np.ndarray]]]:
    """The frames as each export lays them out: whole arrays (diffusion-policy, channels
    last) and per-demo obs (robomimic), held in memory for the anchors."""
    src = open_dataset(dataset)
    whole: dict[str, list[np.ndarray]] = {}
    demos = []
    for ep in src.episodes():
        demo = {}
        for key, rows in ep.items():
            if key.endswith("_spatial_semantic"):
                whole.setdefault(key, []).append(np.moveaxis(rows, 1, -1))
                cam = key.removesuffix("_spatial_semantic")
                demo[f"{cam}_mask"] = np.ascontiguousarray(rows[:, 0, :, :, None])
                demo[f"{cam}_depth"] = np.ascontiguousarray(rows[:, 1, :, :, None])
            else:
                whole.setdefault(key, []).append(rows)
                demo[key] = rows
        demos.append(demo)
    arrays = {k: np.ascontiguousarray(np.concatenate(v)) for k, v in whole.items()}
    arrays["episode_ends"] = np.asarray(src.dataset.episode_ends, np.int64)
    return arrays, demos


def h5py_write(demos: list[dict[str, np.ndarray]], out: Path) -> None:
    """The robomimic anchor: demo groups, obs datasets and actions, written plainly."""
    with h5py.File(out, "w") as f:
        data = f.create_group("data")
        for i, demo in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = len(demo["action"])
            for key, rows in demo.items():
                g.create_dataset("actions" if key == "action" else f"obs/{key}", data=rows)


def main() -> None:
    if {"--check", "--speed"} & {a.split("=")[0] for a in sys.argv[1:]}:
        import runpy  # LeRobot's check and speed run in lerobot's own environment

        runpy.run_path(str(_HERE / "export_lerobot.py"), run_name="__main__")
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demos", type=int, default=8)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="s2-export-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    built = work / f"src-{args.demos}x{args.frames}x{args.size}"
    if not (built / "ds.zarr").is_dir():
        built.mkdir(exist_ok=True)
        t = time.perf_counter()
        build_gt_dataset(built, demos=args.demos, frames=args.frames, size=args.size)
        print(f"built the dataset in {time.perf_counter() - t:.1f} s", flush=True)
    dataset = built / "ds.zarr"
    n = args.demos * args.frames
    subprocess.run([str(REPO / "scripts/export_envs.sh"), "zarr2"], check=True)

    arrays, demos = in_memory(dataset)
    frames_mb = sum(v.nbytes for v in arrays.values()) / 2**20
    print(f"{args.demos} demos x {args.frames} frames, 3 cameras {args.size}px: "
          f"{frames_mb:.0f} MiB in the export's layout", flush=True)  # fmt: skip
    npz = work / "frames.npz"
    np.savez(npz, **arrays)  # type: ignore[arg-type]  # numpy types allow_pickle as a kwarg

    def read() -> None:
        for _ in open_dataset(dataset).episodes():
            pass

    anchor = [str(REPO / ".venv-zarr2/bin/python"), "-c", ZARR2_WRITER, str(npz),
              str(work / "anchor.zarr"), "1", str(VECTOR_CHUNK_ROWS)]  # fmt: skip
    # The export replaces its previous output inside its time (--force); the anchors write
    # into a removed one, as zarr 2's own script above does.

    def zarr2_write() -> tuple[float, float]:
        run = subprocess.run(anchor, check=True, capture_output=True, text=True)
        wall, cpu = run.stdout.split()  # the write alone, timed inside (not the start-up)
        return float(wall), float(cpu)

    # Alternated, round by round, the best of each kept: a shared machine's load moves every
    # figure of a round alike. CPU time too (all threads), which other processes move less.
    wall: dict[str, float] = {}
    cpu: dict[str, float] = {}
    for _ in range(args.repeat):
        times = {
            "read": timed(read),
            "dp": timed(lambda: export_diffusion_policy(dataset, work / "dp.zarr", force=True)),
            "dp_anchor": zarr2_write(),
            "rm": timed(lambda: export_robomimic(dataset, work / "rm.hdf5", force=True)),
            "rm_anchor": timed(lambda: h5py_write(demos, work / "anchor.hdf5")),
        }
        wall = {k: min(w, wall.get(k, w)) for k, (w, _) in times.items()}
        cpu = {k: min(c, cpu.get(k, c)) for k, (_, c) in times.items()}

    names = {
        "read": "read the dataset + imported store",
        "dp": "s2 export --to diffusion-policy",
        "dp_anchor": "zarr 2.18 write (anchor)",
        "rm": "s2 export --to robomimic",
        "rm_anchor": "h5py write (anchor)",
    }
    print(f"{'':36s} {'wall':>8s} {'cpu':>8s}  frames/s (wall)")
    for key, name in names.items():
        print(f"{name:36s} {wall[key]:7.3f}s {cpu[key]:7.3f}s  {n / wall[key]:8.0f}")
    ratios = {}
    for what, tt in (("wall", wall), ("cpu", cpu)):
        ratios[f"diffusion-policy: (read + zarr 2 write) / export, {what}"] = (
            tt["read"] + tt["dp_anchor"]
        ) / tt["dp"]
        ratios[f"robomimic: (read + h5py write) / export, {what}"] = (
            tt["read"] + tt["rm_anchor"]
        ) / tt["rm"]
    for what, tt in (("wall", wall),):
        ratios[f"diffusion-policy: zarr 2 write alone / export, {what}"] = (
            tt["dp_anchor"] / tt["dp"]
        )
        ratios[f"robomimic: h5py write alone / export, {what}"] = tt["rm_anchor"] / tt["rm"]
    for name, r in ratios.items():
        print(f"{name:56s} {r:5.2f}x" + ("  (goal >= 0.8)" if "read +" in name else ""))
    print(json.dumps({k: round(v, 3) for k, v in ratios.items()}))


if __name__ == "__main__":
    main()
