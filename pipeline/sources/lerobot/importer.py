"""A local LeRobot v3.0 dataset in, an imported store out, episode by episode in order.

- RGB video features (and RGB image features) become cameras named by their feature key
  (`observation.images.front`), decoded with PyAV at each frame's timestamp;
- one-channel image features become per-frame maps (T, H, W) of the file's pixel type: an
  8-bit grey image uint8, a depth map (`is_depth_map`) float32;
- `action` becomes data/action (float32); every other numeric feature except lerobot's own
  columns (timestamp, frame_index, episode_index, index, task_index) a low-dim array named by
  its key (`observation.state`), float32 when it holds floats;
- each episode's tasks become its instruction (several joined with "; "), its name
  `episode_<index>`; the fps goes into the store's `source` record, which an export reads.

Everything is checked before it is written (`reading`); a refusal leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from pipeline import schema
from pipeline.config import LerobotSourceConfig, to_dict
from pipeline.errors import SourceError
from pipeline.sources.digest import BackgroundDigests
from pipeline.sources.lerobot import reading as rd
from pipeline.sources.lerobot.reading import Dataset, Episode
from pipeline.sources.nonfinite import NonFinite
from pipeline.store import StoreWriter
from pipeline.store.outputs import check_output

REPORTED = ("nonfinite", "warnings")


@dataclass
class LerobotImportReport:
    episodes: int = 0
    frames: int = 0
    cameras: list[str] = field(default_factory=list)
    lowdim: list[str] = field(default_factory=list)
    maps: list[str] = field(default_factory=list)
    nonfinite: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> str:
        extra = f", {sum(self.nonfinite.values())} non-finite values kept" if self.nonfinite else ""
        return f"{self.episodes} episodes, {self.frames} frames{extra}"


@dataclass
class _Plan:
    cameras: list[str]
    maps: list[str]
    lowdim: list[str]
    warnings: list[str]


def _plan(ds: Dataset, cfg: LerobotSourceConfig) -> _Plan:
    rgb = [
        k
        for k, f in ds.features.items()
        if f.dtype in ("video", "image") and f.shape[2] == 3 and not f.depth_map
    ]
    warnings = []
    if cfg.cameras is not None:
        if missing := [c for c in cfg.cameras if c not in rgb]:
            raise SourceError(
                f"{ds.root}: has no RGB video or image feature {missing[0]!r} "
                f"(it has {', '.join(rgb) or 'none'})"
            )
        rgb = list(cfg.cameras)
    maps = [k for k, f in ds.features.items() if f.dtype == "image" and f.shape[2] == 1]
    for k, f in ds.features.items():
        if f.dtype == "video" and (f.shape[2] != 3 or f.depth_map):
            warnings.append(f"{k}: a {f.shape[2]}-channel or depth video is not imported")
    lowdim = [k for k in ds.numeric if k != "action"]
    return _Plan(rgb, maps, lowdim, warnings)


def _map_dtype(ft: rd.Feature) -> np.dtype:
    return np.dtype(np.float32) if ft.depth_map else np.dtype(np.uint8)


def _vector_dtype(ft: rd.Feature) -> np.dtype:
    dt = np.dtype(ft.dtype)
    return np.dtype(np.float32) if dt.kind == "f" else np.dtype(np.uint8) if dt.kind == "b" else dt


class _Data:
    """The data parquet files, one held at a time (episodes are in order)."""

    def __init__(self, ds: Dataset, columns: list[str]) -> None:
        self.ds, self.columns = ds, columns
        self.path: Path | None = None
        self.table: pa.Table | None = None

    def episode(self, ep: Episode, where: str) -> pa.Table:
        if ep.data_file != self.path:
            names = rd.arrow(ep.data_file, "the frames", lambda: pq.read_schema(ep.data_file).names)
            if missing := [c for c in self.columns if c not in names]:
                raise SourceError(
                    f"{ep.data_file}: has no column {missing[0]}, which meta/info.json lists "
                    f"as a feature; {rd.REBUILD}"
                )
            self.table = rd.arrow(
                ep.data_file,
                "the frames",
                lambda: pq.read_table(ep.data_file, columns=self.columns),
            )
            self.path = ep.data_file
        assert self.table is not None
        table = self.table
        rows = rd.arrow(
            ep.data_file,
            "the frames",
            lambda: table.filter(pc.equal(table.column("episode_index"), ep.index)),
        )
        if len(rows) != ep.length:
            raise SourceError(
                f"{ep.data_file}: {where} has {len(rows)} frames; meta/episodes says "
                f"{ep.length}; {rd.REBUILD}"
            )
        frame = np.asarray(rows.column("frame_index").to_numpy(zero_copy_only=False))
        index = np.asarray(rows.column("index").to_numpy(zero_copy_only=False))
        if not (
            np.array_equal(frame, np.arange(ep.length))
            and np.array_equal(index, np.arange(ep.start, ep.start + ep.length))
        ):
            raise SourceError(
                f"{ep.data_file}: {where}'s frames are not in order (frame_index 0, 1, ... and "
                f"index from {ep.start}); {rd.REBUILD}"
            )
        return rows


def _write(
    ds: Dataset, plan: _Plan, writer: StoreWriter, finite: NonFinite, progress: bool
) -> None:
    feats = ds.features
    for key in plan.cameras:
        writer.add_array(key, feats[key].shape, np.uint8)
    for key in plan.maps:
        writer.add_array(key, feats[key].shape[:2], _map_dtype(feats[key]))
    for key in plan.lowdim:
        ft = feats[key]
        writer.add_array(key, () if ft.shape == (1,) else ft.shape, _vector_dtype(ft))
    writer.add_array("action", feats["action"].shape, np.float32)
    columns = ["episode_index", "frame_index", "index", "action", *plan.lowdim, *plan.maps]
    columns += [k for k in plan.cameras if feats[k].dtype == "image"]
    data = _Data(ds, columns)
    total = sum(e.length for e in ds.episodes)
    bar = tqdm(total=total, unit="frame", desc=f"import {ds.root.name}", disable=not progress)
    with bar:
        for ep in ds.episodes:
            where = f"episode {ep.index}"
            rows = data.episode(ep, where)
            for key in plan.cameras:
                ft = feats[key]
                frames = (
                    rd.decode_video(ds, ep, ft, where)
                    if ft.dtype == "video"
                    else rd.images(rows, ft, f"{ep.data_file}: {where}")
                )
                writer.append(key, frames)
            for key in plan.maps:
                frames = rd.images(rows, feats[key], f"{ep.data_file}: {where}")
                want = _map_dtype(feats[key])
                if frames.dtype != want and not (want.kind == "f" and frames.dtype.kind in "iuf"):
                    raise SourceError(
                        f"{ep.data_file}: {where}: {key} frames are {frames.dtype}; a "
                        "one-channel image is read as 8-bit grey (or a depth map as numbers)"
                    )
                writer.append(key, frames.astype(want))
            for key in [*plan.lowdim, "action"]:
                ft = feats[key]
                values = rd.numeric(rows, ft, f"{ep.data_file}: {where}")
                with np.errstate(over="ignore"):
                    stored = values.astype(np.float32 if key == "action" else _vector_dtype(ft))

                def at(row: int, ep: Episode = ep) -> str:
                    return f"{ds.root}: episode {ep.index} frame {row}"

                finite.check(key, stored, at)
                writer.append(key, stored)
            writer.end_episode()
            bar.update(ep.length)
    writer.set_meta(schema.EPISODE_NAME, np.array([f"episode_{e.index:06d}" for e in ds.episodes]))
    writer.set_meta(schema.EPISODE_INSTRUCTION, np.array(["; ".join(e.tasks) for e in ds.episodes]))


def _folder_sha256(root: Path, digests: dict[Path, str], files: list[Path]) -> str:
    """One digest of the folder: each file's path inside it and sha256, in path order."""
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(f"{f.relative_to(root).as_posix()}\0{digests[f.resolve()]}\n".encode())
    return h.hexdigest()


def import_lerobot(
    cfg: LerobotSourceConfig,
    out: str | Path,
    *,
    inputs: Sequence[Path] | None = None,
    force: bool = False,
    progress: bool = False,
) -> LerobotImportReport:
    """Import a LeRobot v3.0 dataset folder into an 'imported' store at `out`.

    The importer shape every source kind shares (`pipeline.sources.import_source`). Raises
    SourceError / StoreError on bad input, in which case nothing is written."""
    if inputs is not None and len(inputs) != 1:
        raise SourceError(f"a LeRobot source is one folder; got {len(inputs)} inputs")
    src, out = Path(inputs[0] if inputs else cfg.path), Path(out)
    check_output(out, inputs=[src], force=force)
    ds = rd.open_dataset(src)
    plan = _plan(ds, cfg)
    files = sorted(p for p in src.rglob("*") if p.is_file())
    finite = NonFinite(cfg.on_nonfinite)
    report = LerobotImportReport(cameras=plan.cameras, lowdim=plan.lowdim, maps=plan.maps)
    with (
        contextlib.closing(BackgroundDigests(files, str(src))) as digest,
        StoreWriter(out, "imported", force=force, inputs=[src], storage=cfg.storage) as w,
    ):
        _write(ds, plan, w, finite, progress)
        report.nonfinite, report.warnings = finite.report(), plan.warnings
        source = {
            "kind": "lerobot",
            "path": str(src),
            "sha256": _folder_sha256(src, digest.digests(), files),
            "fps": ds.fps,
            "codebase_version": ds.info.get("codebase_version"),
            "robot_type": ds.info.get("robot_type"),
        }
        attrs: dict[str, Any] = schema.provenance(
            params=to_dict(cfg),
            source=source,
            cameras=plan.cameras,
            lowdim=plan.lowdim,
            maps=plan.maps,
            import_report={k: v for k, v in asdict(report).items() if k in REPORTED},
        )
        w.commit(attrs)
    report.episodes, report.frames = len(ds.episodes), sum(e.length for e in ds.episodes)
    return report
