"""`s2 export DATASET --to lerobot OUT/`: an assembled dataset as a LeRobot v3.0 dataset.

What goes where (the layout: `pipeline.sources.lerobot.layout`):

- each camera's RGB frames (from the imported store the dataset was built from) as a video
  feature `observation.images.<camera>`: AV1 (libsvtav1, lerobot's default, crf 30, a key frame
  every 2 frames) or H.264 (libx264) where this PyAV has no AV1 encoder; lossy, yuv420p;
- each camera's mask as an image feature `observation.images.<camera>_mask`: (H, W, 1) 8-bit
  grey PNG, lossless (it is z_f x 255, as the mask store holds it; a reader's [0, 1] value
  rounds back to the dataset's float16 exactly);
- each camera's depth as an image feature `observation.images.<camera>_depth`: (H, W, 1)
  32-bit float TIFF (deflate), lossless (float16 -> float32 is exact), flagged `is_depth_map`;
- the low-dim arrays, concatenated in the dataset's order, as `observation.state` (float32;
  `names` say which array each column came from), the actions as `action`;
- each episode's instruction as its task (`meta/tasks.parquet`), its name kept in
  `meta/s2_export.json` with the dataset's provenance;
- the frame rate from the source (a bag import's `fps`, a robosuite file's `control_freq`, a
  LeRobot import's fps) or `--fps`; a dataset with no fixed rate is refused.

Statistics are computed as lerobot computes them (`pipeline.exports.lerobot_stats`). The
output appears whole or not at all (`pipeline.store.outputs.claim_output`).
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image
from tqdm import tqdm

from pipeline import __version__, schema
from pipeline.errors import StoreError
from pipeline.exports import lerobot_stats as st
from pipeline.exports.common import open_dataset
from pipeline.sources.lerobot import layout as lr
from pipeline.store import Store
from pipeline.store.outputs import PRODUCER, check_output, claim_output

WHAT = "a LeRobot dataset written by s2-pipeline"
VIDEO_CODECS = ("libsvtav1", "libx264")  # the first this PyAV can encode is used
VIDEO_OPTIONS = {
    "libsvtav1": {"g": "2", "crf": "30", "preset": "12"},  # lerobot's encode_video_frames
    "libx264": {"g": "2", "crf": "23", "preset": "veryfast"},
}
MAX_FPS = 1000.0


@dataclass
class LerobotExportReport:
    """What an export wrote."""

    out: Path
    episodes: int = 0
    frames: int = 0
    fps: float = 0.0
    codec: str = ""
    features: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (
            f"{self.episodes} episodes, {self.frames} frames at {self.fps:g} fps, "
            f"{len(self.features)} features, videos in {self.codec}"
        )


def is_export(path: Path) -> bool:
    """A LeRobot dataset this project exported (what `--force` may replace)."""
    try:
        record = json.loads((path / lr.EXPORT_RECORD).read_bytes())
        return bool(record.get("producer", {}).get("name") == PRODUCER)
    except (OSError, ValueError, AttributeError):
        return False


def video_codec() -> str:
    available = av.codecs_available
    for name in VIDEO_CODECS:
        if name in available:
            return name
    raise StoreError(f"this PyAV ({av.__version__}) has none of {', '.join(VIDEO_CODECS)}")


def source_fps(ds: Store, imported: Store) -> float | None:
    """The source's fixed frame rate, where it records one."""
    source = ds.attrs.get(schema.ATTR_SOURCE) or {}
    params = imported.attrs.get(schema.ATTR_PARAMS) or {}
    found: Any = None
    if isinstance(source, dict):
        found = source.get("fps")
        env = source.get("env_args")
        if found is None and isinstance(env, dict):
            kwargs = env.get("env_kwargs")
            found = kwargs.get("control_freq") if isinstance(kwargs, dict) else None
    if found is None and isinstance(params, dict) and params.get("kind") == "bags":
        found = params.get("fps")
    if isinstance(found, bool) or not isinstance(found, int | float):
        return None
    return float(found) if math.isfinite(found) and found > 0 else None


def _fps(dataset: Path, ds: Store, imported: Store, given: float | None) -> float:
    rate = given if given is not None else source_fps(ds, imported)
    if rate is None:
        raise StoreError(
            f"{dataset}: its episodes have no fixed frame rate on record (the source is not a "
            "bag import, a robosuite file with control_freq or a LeRobot dataset), and a "
            "LeRobot dataset needs one: pass --fps (exports.<name>.fps for an export stage)"
        )
    if not (math.isfinite(rate) and 0 < rate <= MAX_FPS):
        raise StoreError(f"{dataset}: --fps {rate!r} is not a rate in (0, {MAX_FPS:g}]")
    return rate


@dataclass
class _Plan:
    """What the export writes: features and where each comes from."""

    fps: float
    codec: str
    cameras: list[str]  # imported RGB arrays
    lowdim: list[str]
    features: dict[str, dict[str, Any]]
    state_dim: int
    action_dim: int


def _plan(dataset: Path, ds: Store, src: Store, rate: float) -> _Plan:
    cameras = [str(c) for c in ds.attrs.get(schema.ATTR_CAMERAS) or []]
    lowdim = [k for k in ds.attrs.get(schema.ATTR_LOWDIM) or [] if k != "action"]
    if not cameras:
        raise StoreError(f"{dataset}: covers no camera; there is nothing to export")
    codec = video_codec()
    feats: dict[str, dict[str, Any]] = {}
    for cam in cameras:
        h, w = src.array(cam).shape[1:3]
        sh, sw = ds.array(schema.spatial_semantic_key(cam)).shape[2:]
        if (h, w) != (sh, sw):
            raise StoreError(
                f"{dataset}: camera {cam} is {h}x{w} but its channels are {sh}x{sw}; rebuild it"
            )
        if h % 2 or w % 2:
            raise StoreError(
                f"{src.path}: camera {cam} is {h}x{w}; LeRobot's yuv420p videos need even "
                "sides: import it with an even --size"
            )
        feats[lr.rgb_key(cam)] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": lr.IMAGE_NAMES,
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "av1" if codec == "libsvtav1" else "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": round(rate),
                "video.channels": 3,
                "has_audio": False,
            },
        }
        feats[lr.mask_key(cam)] = {"dtype": "image", "shape": [h, w, 1], "names": lr.IMAGE_NAMES}
        feats[lr.depth_key(cam)] = {
            "dtype": "image",
            "shape": [h, w, 1],
            "names": lr.IMAGE_NAMES,
            "info": {"is_depth_map": True},
        }
    names: list[str] = []
    for key in lowdim:
        arr = ds.array(key)
        width = math.prod(arr.shape[1:])
        names += [key] if arr.ndim == 1 else [f"{key}.{i}" for i in range(width)]
    action = ds.array("action")
    action_dim = math.prod(action.shape[1:])
    if names:
        feats[lr.STATE] = {"dtype": "float32", "shape": [len(names)], "names": names}
    feats[lr.ACTION] = {
        "dtype": "float32",
        "shape": [action_dim],
        "names": [f"action.{i}" for i in range(action_dim)],
    }
    feats.update(json.loads(json.dumps(lr.DEFAULT_FEATURES)))
    return _Plan(rate, codec, cameras, lowdim, feats, len(names), action_dim)


class _Files:
    """Files of one kind (a camera's videos, the data), rolled over past a size."""

    def __init__(self, root: Path, template: str, limit_mb: int, **names: str) -> None:
        self.root, self.template, self.limit, self.names = root, template, limit_mb, names
        self.n = 0

    @property
    def index(self) -> tuple[int, int]:
        return lr.chunk_file(self.n)

    def path(self) -> Path:
        chunk, file = self.index
        p = self.root / self.template.format(chunk_index=chunk, file_index=file, **self.names)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def full(self) -> bool:
        p = self.path()
        return p.exists() and p.stat().st_size >= self.limit * 2**20


class _Video:
    """One camera's video files: episodes back to back, frame i of a file at i / fps."""

    def __init__(self, root: Path, key: str, plan: _Plan) -> None:
        self.files = _Files(root, lr.VIDEO_PATH, lr.VIDEO_FILE_MB, video_key=key)
        self.codec, self.rate = plan.codec, Fraction(plan.fps).limit_denominator(1001)
        self.container: Any = None
        self.stream: Any = None
        self.frames = 0

    def _open(self, h: int, w: int) -> None:
        self.container = av.open(str(self.files.path()), "w")
        self.stream = self.container.add_stream(
            self.codec, rate=self.rate, options=VIDEO_OPTIONS[self.codec]
        )
        self.stream.width, self.stream.height, self.stream.pix_fmt = w, h, "yuv420p"
        self.stream.time_base = 1 / self.rate
        self.frames = 0

    def _close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = None

    def episode(self, frames: np.ndarray) -> dict[str, Any]:
        """Append an episode's (T, H, W, 3) frames; its episode-metadata columns."""
        if self.container is not None and self.files.full():
            self._close()
            self.files.n += 1
        if self.container is None:
            self._open(*frames.shape[1:3])
        start = self.frames
        for frame in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            vf.pts = self.frames
            self.frames += 1
            for packet in self.stream.encode(vf):
                self.container.mux(packet)
        chunk, file = self.files.index
        return {
            "chunk_index": chunk,
            "file_index": file,
            "from_timestamp": float(start / self.rate),
            "to_timestamp": float(self.frames / self.rate),
        }

    def close(self) -> None:
        self._close()


def _png(mask: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(mask).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _tiff(depth: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(depth.astype(np.float32)).save(
        buf, format="TIFF", compression="tiff_adobe_deflate"
    )
    return buf.getvalue()


def _image_column(frames: Sequence[bytes]) -> pa.Array:
    return pa.StructArray.from_arrays(
        [pa.array(list(frames), pa.binary()), pa.nulls(len(frames), pa.string())],
        names=["bytes", "path"],
    )


def _vectors(rows: np.ndarray) -> pa.Array:
    flat = np.ascontiguousarray(rows, np.float32).reshape(len(rows), -1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat.shape[1])


def _chw(frames: np.ndarray) -> np.ndarray:
    return frames.transpose(0, 3, 1, 2) if frames.ndim == 4 else frames[:, None]


class _Writer:
    """The export being written into `root` (the claim's partial folder)."""

    def __init__(self, root: Path, plan: _Plan) -> None:
        self.root, self.plan = root, plan
        self.videos = {lr.rgb_key(c): _Video(root, lr.rgb_key(c), plan) for c in plan.cameras}
        self.data = _Files(root, lr.DATA_PATH, lr.DATA_FILE_MB)
        self.data_writer: pq.ParquetWriter | None = None
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.ep_stats: dict[str, list[st.Stats]] = {k: [] for k in plan.features}
        self.frames = 0

    def episode(
        self, index: int, task: str, rgb: dict[str, np.ndarray], arrays: dict[str, np.ndarray]
    ) -> None:
        plan = self.plan
        n = len(arrays["action"])
        task_index = self.tasks.setdefault(task, len(self.tasks))
        row: dict[str, Any] = {"episode_index": index, "tasks": [task], "length": n}
        stats: dict[str, st.Stats] = {}
        columns: dict[str, pa.Array] = {}
        sample = st.sample_indices(n)
        for cam in plan.cameras:
            key = lr.rgb_key(cam)
            for name, value in self.videos[key].episode(rgb[cam]).items():
                row[f"videos/{key}/{name}"] = value
            stats[key] = st.image_stats(st.downsample(_chw(rgb[cam][sample])), 255.0)
            z = arrays[schema.spatial_semantic_key(cam)]
            mask = np.rint(z[:, 0].astype(np.float32) * schema.MASK_SCALE).astype(np.uint8)
            depth = z[:, 1].astype(np.float32)
            columns[lr.mask_key(cam)] = _image_column([_png(m) for m in mask])
            columns[lr.depth_key(cam)] = _image_column([_tiff(d) for d in depth])
            stats[lr.mask_key(cam)] = st.image_stats(st.downsample(_chw(mask[sample])), 255.0)
            stats[lr.depth_key(cam)] = st.image_stats(st.downsample(_chw(depth[sample])), 1.0)
        if plan.lowdim:
            state = np.concatenate(
                [arrays[k].reshape(n, -1).astype(np.float32) for k in plan.lowdim], axis=1
            )
            columns[lr.STATE] = _vectors(state)
            stats[lr.STATE] = st.numeric_stats(state)
        action = arrays["action"].reshape(n, -1).astype(np.float32)
        columns[lr.ACTION] = _vectors(action)
        stats[lr.ACTION] = st.numeric_stats(action)
        frame_index = np.arange(n, dtype=np.int64)
        defaults: dict[str, np.ndarray] = {
            "timestamp": (frame_index / plan.fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(n, index, np.int64),
            "index": np.arange(self.frames, self.frames + n, dtype=np.int64),
            "task_index": np.full(n, task_index, np.int64),
        }
        for key, values in defaults.items():
            columns[key] = pa.array(values)
            stats[key] = st.numeric_stats(values)
        order = [k for k in plan.features if k in columns]
        table = pa.table({k: columns[k] for k in order})
        self._write_data(table)
        chunk, file = self.data.index
        row.update(
            {
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": self.frames,
                "dataset_to_index": self.frames + n,
            }
        )
        for key, s in stats.items():
            self.ep_stats[key].append(s)
            for name, value in s.items():
                row[f"stats/{key}/{name}"] = np.asarray(value).tolist()
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        self.episodes.append(row)
        self.frames += n

    def _write_data(self, table: pa.Table) -> None:
        if self.data_writer is not None and self.data.full():
            self.data_writer.close()
            self.data_writer = None
            self.data.n += 1
        if self.data_writer is None:
            self.data_writer = pq.ParquetWriter(
                self.data.path(), table.schema, compression="snappy"
            )
        self.data_writer.write_table(table)

    def finish(self, record: dict[str, Any]) -> None:
        for video in self.videos.values():
            video.close()
        if self.data_writer is not None:
            self.data_writer.close()
            self.data_writer = None
        meta = self.root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(
            pa.Table.from_pylist(self.episodes),
            self.root / lr.EPISODES_PATH.format(chunk_index=0, file_index=0),
        )
        tasks = pd.DataFrame(
            {"task_index": list(self.tasks.values())}, index=pd.Index(list(self.tasks))
        )
        tasks.to_parquet(self.root / lr.TASKS)
        plan = self.plan
        stats = {k: st.to_json(st.aggregate(v)) for k, v in self.ep_stats.items() if v}
        info = {
            "codebase_version": lr.CODEBASE_VERSION,
            "robot_type": None,
            "total_episodes": len(self.episodes),
            "total_frames": self.frames,
            "total_tasks": len(self.tasks),
            "chunks_size": lr.CHUNK_SIZE,
            "data_files_size_in_mb": lr.DATA_FILE_MB,
            "video_files_size_in_mb": lr.VIDEO_FILE_MB,
            "fps": int(plan.fps) if float(plan.fps).is_integer() else plan.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": lr.DATA_PATH,
            "video_path": lr.VIDEO_PATH,
            "features": plan.features,
        }
        for name, value in ((lr.INFO, info), (lr.STATS, stats), (lr.EXPORT_RECORD, record)):
            (self.root / name).write_text(json.dumps(value, indent=2) + "\n")


def export_lerobot(
    dataset: str | Path,
    out: str | Path,
    force: bool = False,
    *,
    fps: float | None = None,
    progress: bool = False,
) -> LerobotExportReport:
    """Write the assembled dataset `dataset` as a LeRobot v3.0 dataset folder `out`.

    Refuses (StoreError, nothing written) a store that is not a dataset, one whose imported
    store is not here or not the one it was built from, one with no fixed frame rate and no
    `fps`, frames with an odd side, and an output that exists (unless `force` and it is an
    export of ours)."""
    dataset, out = Path(dataset), Path(out)
    check_output(out, inputs=[dataset], force=force, owned=is_export, what=WHAT)
    source = open_dataset(dataset, rgb_optional=False)  # with the imported store it records
    ds, src = source.dataset, source.imported
    assert src is not None
    if ds.n_episodes == 0:
        raise StoreError(f"{dataset}: has no episodes; there is nothing to export")
    plan = _plan(dataset, ds, src, _fps(dataset, ds, src, fps))
    instructions = ds.meta_strings(schema.EPISODE_INSTRUCTION)
    keys = [schema.spatial_semantic_key(c) for c in plan.cameras] + plan.lowdim + ["action"]
    record = {
        "producer": {"name": PRODUCER, "version": __version__},
        "dataset": ds.record(),
        "imported": src.record(),
        "episode_names": ds.episode_names,
        "channels": {
            "rgb": f"video, {plan.codec}, lossy (yuv420p)",
            "mask": "image, 8-bit grey PNG, lossless",
            "depth": "image, 32-bit float TIFF, lossless",
        },
    }
    report = LerobotExportReport(Path(out), fps=plan.fps, codec=plan.codec)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner unless told errors only
    bar = tqdm(total=ds.n_frames, desc=f"export {dataset.name}", unit="frame", disable=not progress)
    inputs = [dataset, src.path]
    with bar, claim_output(out, inputs=inputs, force=force, owned=is_export, what=WHAT) as claim:
        claim.tmp.mkdir()
        writer = _Writer(claim.tmp, plan)
        try:
            for i in range(ds.n_episodes):
                rgb = src.episode(i, plan.cameras)
                arrays = ds.episode(i, keys)
                writer.episode(i, instructions[i], rgb, arrays)
                bar.update(len(arrays["action"]))
            writer.finish(record)
        finally:
            for video in writer.videos.values():
                video.close()
            if writer.data_writer is not None:
                writer.data_writer.close()
        ds.check_current()
        src.check_current()
        claim.commit()
    report.episodes, report.frames = ds.n_episodes, ds.n_frames
    report.features = list(plan.features)
    return report
