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

5. Real recordings (../shared/realdata, or --realdata): the robomimic Lift image84 file and the
   camera images of the ROS bags. For each camera: the source's own bytes, every lossless
   candidate over the whole stream (those `images: auto` measures and the others), what auto
   chose on its sample and the store's camera bytes, import time against a plain read plus the
   chosen codec's own encode, and a random 16-frame window read against an uncompressed store
   of the same chunking.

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

# Run as a script, this folder is sys.path[0], where benchmarks/pipeline.py would hide the
# `pipeline` package: the repository root goes first, as in benchmarks/features.py.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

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


def best_cpu(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, float]:
    """Least CPU time (every thread of this process) of each function: on a shared machine
    the fairer comparison, as other processes' load does not count."""
    import resource

    def cpu() -> float:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    times = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            t = cpu()
            fn()
            times[name] = min(times[name], cpu() - t)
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


# -- 5. real recordings -----------------------------------------------------------------------


def real_candidates() -> dict[str, tuple[Callable[[np.ndarray], bytes], int]]:
    """Every lossless candidate measured on the real files: encoder and frames per chunk."""
    import numcodecs
    from s2_zarr_codecs import DeltaZstd

    from pipeline.store import codecs

    def named(images: ImageCodec, chunk: int) -> tuple[Callable[[np.ndarray], bytes], int]:
        cfg = StorageConfig(images=images, chunk_frames=chunk)
        return codecs.codec_for(
            "imported", "data/cam_image", (8, 8, 3), np.dtype("u1"), cfg
        ).encode, chunk

    out: dict[str, tuple[Callable[[np.ndarray], bytes], int]] = {
        f"{c}@{n}": named(c, n) for c, n in codecs.AUTO_CANDIDATES
    }

    def plain(codec: Any) -> Callable[[np.ndarray], bytes]:
        return lambda x: bytes(codec.encode(x))

    for level in (3, 9):
        out[f"plain zstd-{level}@16"] = (plain(numcodecs.Zstd(level=level)), 16)
    for clevel in (3, 5):
        b = numcodecs.Blosc("zstd", clevel, numcodecs.Blosc.SHUFFLE, blocksize=0)
        out[f"blosc zstd-{clevel} shuffle@16"] = (plain(b), 16)
    out["delta-zstd-3@32"] = (DeltaZstd(level=3).encode_frames, 32)
    out["delta-zstd@64"] = named("delta-zstd", 64)
    out["h264-lossless@16"] = named("h264-lossless", 16)
    out["h264-lossless@32"] = named("h264-lossless", 32)
    return out


def encoded_bytes(encode: Callable[[np.ndarray], bytes], chunk: int, frames: np.ndarray) -> int:
    return sum(
        len(encode(np.ascontiguousarray(frames[s : s + chunk])))
        for s in range(0, len(frames), chunk)
    )


def bag_frames(path: Path, work: Path) -> dict[str, tuple[np.ndarray, int]]:
    """Each image topic of a bag: its frames (the project's decoder) and their message bytes."""
    from pipeline.sources.bags.files import Stager, find_bags
    from pipeline.sources.bags.images import decode_image
    from pipeline.sources.bags.reading import deserialize, messages, open_bag

    out: dict[str, tuple[list[np.ndarray], int]] = {}
    for bag in find_bags([path]):
        with open_bag(bag, Stager(work / "stage")) as reader:
            conns = [
                c for c in reader.connections if c.msgtype.endswith(("/Image", "/CompressedImage"))
            ]
            for conn, _, raw in messages(reader, conns, bag):
                msg = deserialize(reader, raw, conn, bag)
                frame = decode_image(msg, conn.topic)
                if frame.ndim == 3 and frame.shape[-1] == 3 and frame.dtype == np.uint8:
                    frames, size = out.get(conn.topic, ([], 0))
                    out[conn.topic] = ([*frames, frame], size + len(msg.data))
    return {t: (np.stack(f), n) for t, (f, n) in out.items() if min(f[0].shape[:2]) >= 8}


def window_reads(arr: Any, windows: int) -> float:
    """ms per random 16-frame window (or the whole array, if shorter) through zarr."""
    n = arr.shape[0]
    width = min(WINDOW, n)
    starts = np.random.default_rng(0).integers(0, n - width + 1, windows)
    t = time.perf_counter()
    for s in starts:
        np.asarray(arr[int(s) : int(s) + width])
    return (time.perf_counter() - t) / windows * 1e3


def uncompressed_like(path: Path, frames: np.ndarray, chunk: int, shard: int) -> Any:
    import zarr

    arr = zarr.create_array(
        path, shape=frames.shape, dtype=frames.dtype, chunks=(chunk, *frames.shape[1:]),
        shards=(shard, *frames.shape[1:]), compressors=None, fill_value=0,
    )  # fmt: skip
    arr[:] = frames
    return arr


def real_camera(
    label: str, frames: np.ndarray, source_bytes: int, work: Path, windows: int
) -> dict[str, Any]:
    """Candidates over the whole stream, auto's choice and its store, window reads."""
    raw = frames.nbytes
    windows = max(5, min(windows, int(3e7 // frames[0].nbytes)))  # big frames: fewer windows
    sizes = {k: encoded_bytes(enc, n, frames) for k, (enc, n) in real_candidates().items()}
    out = work / f"real-{label.replace('/', '_')}.zarr"
    with StoreWriter(out, "imported", force=True) as w:
        w.write_episode({"cam_image": frames, "action": np.zeros((len(frames), 1), np.float32)})
        w.commit(schema.provenance(params={}, source={}))
    store = Store(out)
    rec = store.attrs["storage"]["data/cam_image"]
    stored = du(out / "data" / "cam_image")
    layout = schema.layout_for(frames.shape[1:], frames.dtype, rec["chunk_rows"])
    plain = uncompressed_like(work / "plain.zarr", frames, layout.chunk_rows, layout.shard_rows)
    arr = store.array("cam_image")
    assert np.array_equal(np.asarray(arr[:]), frames), label  # lossless, exactly
    rounds: dict[str, list[float]] = {"auto": [], "plain": []}
    for _ in range(5):  # alternating, the median of each: the load of a shared machine shifts
        rounds["auto"].append(window_reads(arr, max(1, windows // 5)))
        rounds["plain"].append(window_reads(plain, max(1, windows // 5)))
    read_auto, read_plain = (float(np.median(rounds[k])) for k in ("auto", "plain"))
    shutil.rmtree(work / "plain.zarr")
    shutil.rmtree(out)
    ref = min(source_bytes, sizes["jpegxl@1"], sizes["plain zstd-3@16"])
    print(
        f"[real {label}] {frames.shape[0]} frames {frames.shape[2]}x{frames.shape[1]}: raw "
        f"{raw / 2**20:.2f} MiB, source {source_bytes / raw:.3f} of raw"
    )
    for k, v in sorted(sizes.items(), key=lambda kv: kv[1]):
        print(f"[real {label}]   {k:26s} {v / raw:.4f} of raw")
    print(
        f"[real {label}]   auto chose {rec['auto']['chosen']} on {rec['auto']['sample_frames']} "
        f"frames: store {stored / raw:.4f} of raw; window read {read_auto:.2f} ms "
        f"(uncompressed, same chunking: {read_plain:.2f} ms)"
    )
    return {
        "raw": raw, "source": source_bytes, "stored": stored, "ref": ref,
        "chosen": rec["auto"]["chosen"], "read": read_auto / read_plain,
    }  # fmt: skip


def real_section(realdata: Path, work: Path, quick: bool, repeat: int) -> dict[str, Any]:
    from pipeline.store import codecs

    res: dict[str, Any] = {}
    windows = 50 if quick else 300
    h5 = realdata / "hdf5" / "robomimic_lift_image84_from_robosuite_demo.hdf5"
    if h5.is_file():
        with h5py.File(h5, "r") as f:
            demos = demo_order(list(f["data"].keys()))
            cams = [k for k in f[f"data/{demos[0]}/obs"] if k.endswith("_image")]
            for cam in cams:
                dss = [f[f"data/{d}/obs/{cam}"] for d in demos]
                frames = np.concatenate([ds[()] for ds in dss])
                src = sum(ds.id.get_storage_size() for ds in dss)
                res[f"robomimic {cam}"] = real_camera(
                    f"robomimic {cam}", frames, src, work, windows
                )
        # Import time: the real importer against a plain read plus the chosen codecs' encode.
        chosen = {}
        with h5py.File(h5, "r") as f:
            for cam in cams:
                frames = np.concatenate([f[f"data/{d}/obs/{cam}"][()] for d in demos])
                codec = codecs.choose("imported", f"data/{cam}", frames[: codecs.SPAN_FRAMES])
                chosen[cam] = (codec, frames)

        def encode_all() -> None:
            for codec, frames in chosen.values():
                encoded_bytes(codec.encode, codec.chunk_rows or 1, frames)

        def importer(images: ImageCodec) -> Callable[[], object]:
            cfg = Hdf5SourceConfig(kind="hdf5", path=str(h5), storage=StorageConfig(images))
            return lambda: import_source(cfg, work / f"rm-{images}.zarr", force=True)

        plain_read(h5)
        fns = {"read": lambda: plain_read(h5), "encode": encode_all, "import": importer("auto")}
        fns["import lz4"] = importer("lz4")  # the importer's own costs, with the cheapest codec
        wall, cpu = best(fns, repeat), best_cpu(fns, repeat)
        res["robomimic import"] = {"wall": wall, "cpu": cpu}
        for what, t in (("wall", wall), ("cpu", cpu)):
            print(
                f"[real robomimic] {what} time: import (auto) {t['import']:.2f} s, (lz4) "
                f"{t['import lz4']:.2f} s; plain read {t['read']:.2f} s + chosen encode "
                f"{t['encode']:.2f} s (one thread)"
            )
    for bag in sorted((realdata / "ros1").glob("*.bag")) + sorted(
        (realdata / "ros2_mcap").glob("*.mcap")
    ):
        try:
            topics = bag_frames(bag, work)
        except Exception as exc:  # a bag this benchmark cannot read is reported, not fatal
            print(f"[real {bag.name}] skipped: {str(exc).splitlines()[0]}")
            continue
        for topic, (frames, src) in topics.items():
            label = f"{bag.name} {topic}"
            res[label] = real_camera(label, frames, src, work, windows)
    return res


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


def print_real(real: dict[str, Any]) -> None:
    for label, r in real.items():
        if label == "robomimic import":
            for what, t in r.items():
                ratio = t["import"] / (t["read"] + t["encode"])
                print(
                    f"GOAL real robomimic import / (plain read + chosen encode), {what} time "
                    f"{ratio:.2f} (<= 1.5); with lz4 {t['import lz4'] / t['read']:.2f}x plain read"
                )
            continue
        print(
            f"RATIO real {label}: store {r['stored'] / r['raw']:.4f} of raw ({r['chosen']}); "
            f"source {r['source'] / r['raw']:.4f}"
        )
        print(
            f"GOAL real {label}: store / min(source, jpegxl, zstd-3@16) "
            f"{r['stored'] / r['ref']:.2f} "
            f"(<= 0.8); store / source {r['stored'] / r['source']:.2f} (<= 1); window read / "
            f"uncompressed {r['read']:.2f} (<= 2)"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes: a smoke run")
    ap.add_argument("--repeat", type=int, default=2, help="best of this many runs (default 2)")
    ap.add_argument("--dvc-frames", type=int, default=None, help="frames of the DVC store")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument(
        "--realdata",
        type=Path,
        default=Path(__file__).resolve().parents[1].parent / "shared" / "realdata",
    )
    ap.add_argument("--real-only", action="store_true", help="only section 5 (the real files)")
    args = ap.parse_args()
    q = args.quick
    work = Path(args.workdir or tempfile.mkdtemp(prefix="s2-storage-"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("S2_CACHE_DIR", str(work / "digests"))
    try:
        t0 = time.perf_counter()
        real = real_section(args.realdata, work, q, args.repeat) if args.realdata.is_dir() else {}
        if args.real_only:
            print_real(real)
            return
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
        print_real(real)
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
