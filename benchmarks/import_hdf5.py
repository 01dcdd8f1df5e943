"""Benchmark: HDF5 import wall time vs a plain h5py read of the same datasets, and peak RSS.

    .venv/bin/python benchmarks/import_hdf5.py [--demos 50] [--frames 200] [--workdir DIR]

Writes a RoboCasa-layout sample (50 demos x 200 frames, three 128x128 cameras, uncompressed
and gzip-compressed), reads every imported dataset with h5py into memory, imports the file,
alternating twice and keeping the best of each. Peak RSS is measured in a fresh process for the
file and for one four times as long. Ratios are printed last; goals: import/read <= 1.5, RSS of
the 4x file within 1.2x of the 1x file. Every import, timed or measured for RSS, starts with a
fresh (cold) digest cache ($S2_CACHE_DIR), so it hashes the whole file as a first import does.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from pipeline.config import Hdf5SourceConfig
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import demo_order, import_hdf5


def repeat_file(src: Path, dst: Path, times: int) -> None:
    """A file `times` as long: every demo of `src` copied `times` times under new names."""
    with h5py.File(src, "r") as f, h5py.File(dst, "w") as g:
        f.copy("mask", g)
        g.attrs.update(f.attrs)
        data = g.create_group("data")
        data.attrs.update(f["data"].attrs)
        demos = demo_order(list(f["data"].keys()))
        for r in range(times):
            for i, name in enumerate(demos):
                f.copy(f["data"][name], data, name=f"demo_{r * len(demos) + i + 1}")


def plain_read(path: Path) -> int:
    """The floor: read each dataset the import reads, whole, into memory."""
    total = 0
    with h5py.File(path, "r") as f:
        for name in demo_order(list(f["data"].keys())):
            demo = f["data"][name]
            for key in demo["obs"]:
                total += np.asarray(demo["obs"][key][()]).nbytes
            total += np.asarray(demo["actions"][()]).nbytes
    return total


def cold_cache(work: Path) -> str:
    """A fresh digest cache ($S2_CACHE_DIR) for one import, so it hashes every byte."""
    return tempfile.mkdtemp(prefix="digests-", dir=work)


def peak_rss_mb(src: Path, out: Path) -> float:
    """Peak RSS of an import in a fresh process: VmHWM, the high-water mark of that process's
    own memory (ru_maxrss would carry over this parent's peak through fork and exec)."""
    code = (
        "import sys; from pipeline.config import Hdf5SourceConfig; "
        "from pipeline.sources.hdf5 import import_hdf5; "
        "import_hdf5(Hdf5SourceConfig('hdf5', sys.argv[1]), sys.argv[2], force=True); "
        "print([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1])"
    )
    res = subprocess.run(
        [sys.executable, "-c", code, str(src), str(out)],
        check=True,
        capture_output=True,
        text=True,
        env={**os.environ, "S2_CACHE_DIR": cold_cache(out.parent)},
    )
    return int(res.stdout.split()[-1]) / 1024


def time_pair(path: Path, out: Path) -> tuple[float, float, int]:
    Path(path).read_bytes()  # warm the page cache so both sides read from memory
    best_read = best_import = float("inf")
    nbytes = 0
    for _ in range(2):
        t = time.perf_counter()
        nbytes = plain_read(path)
        best_read = min(best_read, time.perf_counter() - t)
        os.environ["S2_CACHE_DIR"] = cold_cache(out.parent)
        t = time.perf_counter()
        import_hdf5(Hdf5SourceConfig(kind="hdf5", path=str(path)), out, force=True)
        best_import = min(best_import, time.perf_counter() - t)
    return best_read, best_import, nbytes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="s2-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        results = {}
        for label, compress in [("uncompressed", False), ("gzip", True)]:
            src = work / f"sample_{label}.hdf5"
            t = time.perf_counter()
            write_sample_hdf5(
                src, demos=args.demos, frames=args.frames, compress=compress, force=True
            )
            print(
                f"[{label}] wrote {src.name}: {args.demos} demos x {args.frames} frames, "
                f"{src.stat().st_size / 2**20:.0f} MiB in {time.perf_counter() - t:.1f} s"
            )
            read_s, import_s, nbytes = time_pair(src, work / f"{label}.zarr")
            print(
                f"[{label}] plain h5py read {read_s:.2f} s ({nbytes / 2**20 / read_s:.0f} MiB/s), "
                f"import {import_s:.2f} s (cold digest cache)"
            )
            results[label] = import_s / read_s
        src = work / "sample_uncompressed.hdf5"
        long = work / "sample_x4.hdf5"
        repeat_file(src, long, 4)
        rss1 = peak_rss_mb(src, work / "rss1.zarr")
        rss4 = peak_rss_mb(long, work / "rss4.zarr")
        print(
            f"peak RSS: {args.demos * args.frames} frames {rss1:.0f} MiB, "
            f"{4 * args.demos * args.frames} frames {rss4:.0f} MiB (cold digest cache)"
        )
        for label, ratio in results.items():
            print(f"RATIO import/plain-read {label}: {ratio:.2f} (cold digest cache; goal <= 1.5)")
        print(f"RATIO peak RSS 4x/1x: {rss4 / rss1:.2f} (goal <= 1.2)")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
