"""Benchmark: store size, import time, read speed and DVC transfer of each camera-frame codec.

    .venv/bin/python benchmarks/storage.py [--quick] [--repeat 2] [--dvc-frames 10000]

On camera-like frames (pipeline.samples.camera: the sample scene with texture and sigma-2 sensor
noise), side by side in one run, for each `storage.images` choice (lz4, zstd, jpegxl, h264):

1. Two uncompressed robomimic-layout HDF5 files: the 128x128 scene (three cameras) and a 640x480
   wrist-camera stream. Each is imported with each choice, against a plain h5py read of the same
   datasets and a plain read followed by a plain write of the same raw bytes (best of --repeat,
   alternating, warm page cache, warm digest cache so no run hashes the file). Prints bytes per
   frame, size / raw, PSNR against the source, import / plain read, import / (read + write).
2. Chunking: the same frames written with 1, 4 and 16 frames per chunk: store size, a random
   16-frame window read (what the trainer reads) and whole-episode reads (previews, feature
   stages), through zarr.
3. Per-episode overhead of the HDF5 import: a file of many 4-frame demos against one of few long
   demos with the same frames (lz4, so encoding costs the same): (difference) / (demos).
4. `dvc push` then `dvc pull` (after emptying the cache and the workspace) of a --dvc-frames
   store (128x128 frames) with each choice, to a local-directory remote in a temporary git + DVC
   repository.

Ratios and goals are printed last. --quick makes everything small (a smoke run, ~1 minute).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline import schema
from pipeline.config import Hdf5SourceConfig, ImageCodec, StorageConfig
from pipeline.samples.camera import Camera, camera_frames, realistic_episode
from pipeline.sources import import_source
from pipeline.sources.hdf5 import demo_order
from pipeline.store import Store, StoreWriter

CODECS: tuple[ImageCodec, ...] = ("lz4", "zstd", "jpegxl", "h264")
CHUNKS = (1, 4, 16)
WINDOW = 16


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


# -- inputs ---------------------------------------------------------------------------------------


def scene_demos(demos: int, frames: int) -> list[dict[str, np.ndarray]]:
    """The 128x128 scene, three cameras, textured and noisy, as robomimic demos."""
    out = []
    for i in range(demos):
        steps = list(realistic_episode("rice", frames, seed=i))
        demo = {f"obs/{c}_image": np.stack([s[1][c] for s in steps]) for c in steps[0][1]}
        demo["obs/robot0_eef_pos"] = np.stack([s[0].eef_pos for s in steps]).astype(np.float64)
        demo["actions"] = np.stack([s[0].action for s in steps]).astype(np.float64)
        out.append(demo)
    return out


def wide_demos(demos: int, frames: int) -> list[dict[str, np.ndarray]]:
    """A 640x480 wrist camera, cut into demos."""
    frames_all = camera_frames(demos * frames)
    rng = np.random.default_rng(0)
    return [
        {
            "obs/robot0_eye_in_hand_image": frames_all[i * frames : (i + 1) * frames],
            "obs/robot0_eef_pos": rng.normal(size=(frames, 3)),
            "actions": rng.normal(size=(frames, 12)),
        }
        for i in range(demos)
    ]


def write_hdf5(path: Path, demos: list[dict[str, np.ndarray]]) -> Path:
    with h5py.File(path, "w") as f:
        for i, demo in enumerate(demos):
            for key, values in demo.items():
                f.create_dataset(f"data/demo_{i}/{key}", data=values)
    return path


# -- 1. import and size ---------------------------------------------------------------------------


def plain_read(path: Path, sink: Any = None) -> int:
    """Every dataset the import reads, whole, into memory; written to `sink` when given."""
    total = 0
    with h5py.File(path, "r") as f:
        for name in demo_order(list(f["data"].keys())):
            demo = f["data"][name]
            for ds in [*(demo["obs"][k] for k in demo["obs"]), demo["actions"]]:
                values = np.asarray(ds[()])
                total += values.nbytes
                if sink is not None:
                    sink.write(values.data)  # no copy
    return total


def read_write(path: Path, out: Path) -> int:
    with out.open("wb") as sink:
        return plain_read(path, sink)


def best(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, float]:
    """Best wall time of each function, alternating between them `repeat` times."""
    times = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name] = min(times[name], time.perf_counter() - t)
    return times


def import_with(src: Path, out: Path, images: ImageCodec, chunk: int | None = None) -> None:
    storage = StorageConfig(images=images, chunk_frames=chunk)
    cfg = Hdf5SourceConfig(kind="hdf5", path=str(src), storage=storage)
    import_source(cfg, out, force=True)


def _importer(src: Path, out: Path, images: ImageCodec) -> Callable[[], object]:
    return lambda: import_with(src, out, images)


def import_section(label: str, src: Path, work: Path, repeat: int) -> dict[str, dict[str, float]]:
    read_bytes = plain_read(src)  # warms the page cache and the digest cache
    import_with(src, work / "warm.zarr", "lz4")
    fns: dict[str, Callable[[], object]] = {
        "read": lambda: plain_read(src),
        "read+write": lambda: read_write(src, work / "plain.bin"),
    }
    for c in CODECS:
        fns[c] = _importer(src, work / f"{label}-{c}.zarr", c)
    times = best(fns, repeat)
    (work / "plain.bin").unlink()
    with h5py.File(src, "r") as f:
        cams = [k for k in f["data/demo_0/obs"] if k.endswith("_image")]
        frames = sum(f[f"data/{d}/obs/{cams[0]}"].shape[0] for d in f["data"])
        raw = sum(f[f"data/{d}/obs/{c}"].nbytes for d in f["data"] for c in cams)
        source = {
            c: np.concatenate([f[f"data/{d}/obs/{c}"][()] for d in demo_order(f["data"])])
            for c in cams
        }
    print(
        f"[{label}] {frames} frames x {len(cams)} camera(s), raw frames {raw / 2**20:.0f} MiB "
        f"({raw / frames / len(cams) / 1024:.0f} KiB a frame); plain read {times['read']:.2f} s "
        f"({read_bytes / 2**20 / times['read']:.0f} MiB/s), read + write "
        f"{times['read+write']:.2f} s"
    )
    out: dict[str, dict[str, float]] = {}
    for c in CODECS:
        store = Store(work / f"{label}-{c}.zarr")
        stored = sum(du(store.path / "data" / cam) for cam in cams)
        quality = min(psnr(np.asarray(store.array(cam)[:]), source[cam]) for cam in cams)
        out[c] = {
            "bytes_per_frame": stored / frames / len(cams),
            "ratio": stored / raw,
            "psnr": quality,
            "import": times[c],
            "import/read": times[c] / times["read"],
            "import/read+write": times[c] / times["read+write"],
        }
        r = out[c]
        print(
            f"[{label}] {c:6s}: {r['bytes_per_frame'] / 1024:7.1f} KiB/frame, "
            f"size/raw {r['ratio']:.3f} ({1 / r['ratio']:5.1f}x smaller), PSNR "
            f"{'lossless' if quality == float('inf') else f'{quality:.1f} dB'}, import "
            f"{times[c]:.2f} s = {r['import/read']:.2f}x plain read, "
            f"{r['import/read+write']:.2f}x read+write"
        )
    return out


def stills_section(label: str, frames: np.ndarray) -> None:
    """Lossy still-image codecs on the same frames, for comparison with h264: size and PSNR."""
    import imagecodecs

    codecs: dict[str, Callable[[np.ndarray], bytes | bytearray]] = {
        "jpegxl distance 1.0": lambda f: imagecodecs.jpegxl_encode(f, distance=1.0, effort=3),
        "jpegxl distance 0.5": lambda f: imagecodecs.jpegxl_encode(f, distance=0.5, effort=3),
        "avif quality 90": lambda f: imagecodecs.avif_encode(f, level=90, speed=8),
    }
    decode = {"jpegxl": imagecodecs.jpegxl_decode, "avif": imagecodecs.avif_decode}
    for name, encode in codecs.items():
        blobs = [encode(f) for f in frames]
        back = np.stack([decode[name.split()[0]](b) for b in blobs])
        size = sum(len(b) for b in blobs) / frames.nbytes
        print(
            f"[stills {label}] {name}: size/raw {size:.3f} ({1 / size:.1f}x smaller), "
            f"PSNR {psnr(back, frames):.1f} dB"
        )


# -- 2. chunking ----------------------------------------------------------------------------------


def write_store(
    out: Path, episodes: list[np.ndarray], images: ImageCodec, chunk: int | None
) -> None:
    with StoreWriter(
        out, "imported", force=True, storage=StorageConfig(images, chunk_frames=chunk)
    ) as w:
        for ep in episodes:
            w.write_episode({"cam_image": ep, "action": np.zeros((len(ep), 2), np.float32)})
        w.commit(schema.provenance(params={}, source={}))


def read_speeds(path: Path, windows: int) -> tuple[float, float]:
    """(ms per random 16-frame window, ms per frame of whole-episode reads), through zarr."""
    store = Store(path)
    arr = store.array("cam_image")
    starts = np.random.default_rng(0).integers(0, store.n_frames - WINDOW, windows)
    t = time.perf_counter()
    for s in starts:
        np.asarray(arr[int(s) : int(s) + WINDOW])
    window = (time.perf_counter() - t) / windows
    t = time.perf_counter()
    for _ in store.iter_episodes(["cam_image"]):
        pass
    episode = (time.perf_counter() - t) / store.n_frames
    return window * 1e3, episode * 1e3


def chunk_section(label: str, episodes: list[np.ndarray], work: Path, windows: int) -> None:
    raw = sum(e.nbytes for e in episodes)
    for c in CODECS:
        cells = []
        for chunk in CHUNKS:
            out = work / f"chunks-{label}-{c}-{chunk}.zarr"
            write_store(out, episodes, c, chunk)
            window, episode = read_speeds(out, windows)
            size = du(out / "data" / "cam_image") / raw
            cells.append(
                f"{chunk:2d}: {size:.3f} raw, {window:6.1f} ms/window, {episode:5.2f} ms/frame"
            )
            shutil.rmtree(out)
        print(f"[chunks {label}] {c:6s} " + " | ".join(cells))


# -- 3. per-episode overhead ----------------------------------------------------------------------


def episode_section(work: Path, demos: int, repeat: int) -> dict[str, float]:
    steps = scene_demos(1, 4 * demos)[0]
    many = [{k: v[i * 4 : (i + 1) * 4] for k, v in steps.items()} for i in range(demos)]
    few_n = max(1, demos // 100)
    size = len(steps["actions"]) // few_n
    few = [{k: v[i * size : (i + 1) * size] for k, v in steps.items()} for i in range(few_n)]
    a, b = write_hdf5(work / "many.hdf5", many), write_hdf5(work / "few.hdf5", few)
    for src in (a, b):
        import_with(src, work / "ep.zarr", "lz4")  # warm caches
    t = best(
        {
            "import many": lambda: import_with(a, work / "ep.zarr", "lz4"),
            "import few": lambda: import_with(b, work / "ep.zarr", "lz4"),
            "read many": lambda: plain_read(a),
            "read few": lambda: plain_read(b),
        },
        repeat,
    )
    n = demos - few_n
    res = {
        "import": (t["import many"] - t["import few"]) / n * 1e3,
        "read": (t["read many"] - t["read few"]) / n * 1e3,
    }
    print(
        f"[episodes] {demos} demos of 4 frames vs {few_n} of {size}: per demo, import "
        f"{res['import']:.2f} ms, plain read {res['read']:.2f} ms"
    )
    return res


# -- 4. DVC ---------------------------------------------------------------------------------------


def dvc(repo: Path, *args: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "dvc", *args], cwd=repo, check=True, capture_output=True, text=True
    )


def dvc_section(work: Path, frames: int) -> dict[str, tuple[float, float, int]]:
    base = np.stack([c["robot0_eye_in_hand"] for _, c in realistic_episode("rice", 500, seed=0)])
    # Fresh sensor noise on every frame (texture already in `base`): no two frames are equal.
    camera = Camera((128, 128), 7)
    camera.grain[:] = 0
    episodes = [
        np.stack([camera(base[(e * 100 + i) % len(base)]) for i in range(100)])
        for e in range(frames // 100)
    ]
    out: dict[str, tuple[float, float, int]] = {}
    for c in CODECS:
        repo = work / f"dvc-{c}"
        remote = work / f"remote-{c}"
        repo.mkdir()
        subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
        dvc(repo, "init", "-q")
        dvc(repo, "remote", "add", "-d", "team", str(remote))
        write_store(repo / "frames.zarr", episodes, c, None)
        size = du(repo / "frames.zarr")
        dvc(repo, "add", "frames.zarr")
        t = time.perf_counter()
        dvc(repo, "push")
        push = time.perf_counter() - t
        shutil.rmtree(repo / ".dvc" / "cache")
        shutil.rmtree(repo / "frames.zarr")
        t = time.perf_counter()
        dvc(repo, "pull")
        pull = time.perf_counter() - t
        assert Store(repo / "frames.zarr").n_frames == frames
        out[c] = (push, pull, size)
        print(
            f"[dvc] {c:6s}: {frames} frames, {size / 2**20:7.1f} MiB: push {push:5.2f} s, "
            f"pull {pull:5.2f} s"
        )
        shutil.rmtree(repo)
        shutil.rmtree(remote)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes: a smoke run")
    ap.add_argument("--repeat", type=int, default=2, help="best of this many runs (default 2)")
    ap.add_argument("--dvc-frames", type=int, default=None, help="frames of the DVC store")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    q = args.quick
    work = Path(args.workdir or tempfile.mkdtemp(prefix="s2-storage-"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("S2_CACHE_DIR", str(work / "digests"))
    try:
        t0 = time.perf_counter()
        scene = scene_demos(4 if q else 16, 50)
        wide = wide_demos(2 if q else 6, 30)
        print(f"drew the frames in {time.perf_counter() - t0:.0f} s")
        results = {
            "scene 128x128": import_section(
                "scene", write_hdf5(work / "scene.hdf5", scene), work, args.repeat
            ),
            "wide 640x480": import_section(
                "wide", write_hdf5(work / "wide.hdf5", wide), work, args.repeat
            ),
        }
        chunk_section(
            "scene", [d["obs/robot0_agentview_left_image"] for d in scene], work, 50 if q else 200
        )
        chunk_section(
            "wide", [d["obs/robot0_eye_in_hand_image"] for d in wide], work, 10 if q else 40
        )
        per_episode = episode_section(work, 50 if q else 400, args.repeat)
        transfers = dvc_section(work, args.dvc_frames or (1000 if q else 10000))
        print(f"total {time.perf_counter() - t0:.0f} s")
        print()
        for label, res in results.items():
            for c, r in res.items():
                quality = "lossless" if r["psnr"] == float("inf") else f"PSNR {r['psnr']:.1f} dB"
                print(
                    f"RATIO {label} {c}: size/raw {r['ratio']:.3f} ({1 / r['ratio']:.1f}x smaller, "
                    f"{quality}); import/plain-read {r['import/read']:.2f}; "
                    f"import/(read+write) {r['import/read+write']:.2f}"
                )
        for label, res in results.items():
            print(
                f"GOAL {label}: lz4 import/(read+write) {res['lz4']['import/read+write']:.2f} "
                f"(<= 1.2); jpegxl size/raw {res['jpegxl']['ratio']:.3f} (<= 0.75); "
                f"h264 {1 / res['h264']['ratio']:.1f}x smaller (>= 10) at "
                f"{res['h264']['psnr']:.1f} dB (>= 40)"
            )
        print(f"GOAL per-episode import cost {per_episode['import']:.2f} ms (<= 1.5; plain read "
              f"{per_episode['read']:.2f} ms)")  # fmt: skip
        for c, (push, pull, size) in transfers.items():
            print(f"RATIO dvc {c}: push+pull {push + pull:.2f} s, {size / 2**20:.0f} MiB")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
