"""robomimic-schema HDF5 files (RoboCasa's included): import, and the synthetic sample writer.

The only module that imports h5py. Layout read (robomimic's documented dataset structure):
`data/demo_N/{actions, obs/<key>}`, `data.attrs["env_args"]` (JSON), `demo.attrs["ep_meta"]`
(RoboCasa: JSON with `lang`), `mask/<filter key>` (demo names). Everything that can be checked
without reading images is checked before the first frame is written, so bad input fails fast;
images are then streamed in blocks, so memory stays bounded whatever the file's size.
"""

from __future__ import annotations

import contextlib
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from pipeline import schema
from pipeline.config import Hdf5SourceConfig, parse_section, to_dict
from pipeline.errors import SourceError, StoreError
from pipeline.sources.digest import BackgroundDigests
from pipeline.store import StoreWriter

DEMO_RE = re.compile(r"demo_(\d+)")
BLOCK_BYTES = 8 * 2**20  # read this much of a compressed dataset at a time
STATES_TO_OBS = (
    "observations must be extracted first, e.g. with robomimic's "
    "scripts/dataset_states_to_obs.py or RoboCasa's scripts/dataset_states_to_obs.py"
)


@dataclass
class Hdf5ImportReport:
    """What an import did, for the command line and the store's attributes."""

    episodes: int = 0
    frames: int = 0
    cameras: list[str] = field(default_factory=list)
    lowdim: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return f"{self.episodes} episodes, {self.frames} frames"


@dataclass(frozen=True)
class _Read:
    """How the copy reads one dataset, found out once by the plan (each h5py lookup or property
    costs tens of microseconds, so a demo's ~30 of them are not repeated in the copy)."""

    key: str  # obs key, or "action"
    direct: bool  # stored as the store's dtype and uncompressed: read straight into the shard
    block: int  # rows per read otherwise (whole HDF5 chunks)


@dataclass(frozen=True)
class _Plan:
    """What will be imported: validated before anything is written."""

    demos: list[str]
    lengths: list[int]
    reads: list[list[_Read]]  # per demo, cameras then low-dim
    cameras: list[str]
    lowdim: list[str]
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]]  # obs key -> (row shape, dtype)
    action_shape: tuple[int, ...]
    instructions: list[str]
    filters: dict[str, list[int]]  # filter key -> indices into demos
    env_args: Any


def demo_order(names: Sequence[str]) -> list[str]:
    """Demo groups in numeric order (demo_2 before demo_10); other names are not demos."""
    demos = [(int(m.group(1)), n) for n in names if (m := DEMO_RE.fullmatch(n))]
    return [n for _, n in sorted(demos)]


def _open(src: Path) -> h5py.File:
    if not src.is_file():
        raise SourceError(f"{src}: no such file")
    if not h5py.is_hdf5(src):
        raise SourceError(
            f"{src}: not an HDF5 file (no HDF5 signature); expected a robomimic .hdf5"
        )
    try:
        return h5py.File(src, "r")
    except OSError as exc:
        raise SourceError(
            f"{src}: cannot be opened as HDF5, truncated or damaged? ({exc})"
        ) from None


def _decode(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _json_attr(src: Path, where: str, value: Any) -> Any:
    try:
        return json.loads(_decode(value))
    except json.JSONDecodeError:
        raise SourceError(f"{src}: {where} is not valid JSON") from None


def _instruction(src: Path, demo: h5py.Group) -> str:
    if "ep_meta" not in demo.attrs:
        return ""
    meta = _json_attr(src, f"{demo.name}.attrs['ep_meta']", demo.attrs["ep_meta"])
    return str(meta.get("lang", "")) if isinstance(meta, dict) else ""


def _select(
    src: Path, what: str, asked: list[str] | None, default: list[str], present: list[str]
) -> list[str]:
    if asked is None:
        return default
    missing = [k for k in asked if k not in present]
    if missing:
        raise SourceError(
            f"{src}: {what} key {missing[0]!r} is not in obs; keys that exist: {', '.join(present)}"
        )
    return list(dict.fromkeys(asked))


def _plan(
    src: Path,
    f: h5py.File,
    cameras: list[str] | None,
    lowdim: list[str] | None,
    filter_key: str | None,
) -> _Plan:
    data = f.get("data")
    if not isinstance(data, h5py.Group):
        raise SourceError(f"{src}: no 'data' group; not a robomimic-schema file")
    all_demos = demo_order(list(data.keys()))
    if not all_demos:
        raise SourceError(f"{src}: 'data' has no demo_N groups")
    masks = f.get("mask")
    filter_names: dict[str, list[str]] = {}
    if isinstance(masks, h5py.Group):
        for key in masks:
            filter_names[key] = [_decode(v) for v in masks[key][()]]
    demos = all_demos
    if filter_key is not None:
        if filter_key not in filter_names:
            have = ", ".join(filter_names) or "none"
            raise SourceError(f"{src}: no filter key {filter_key!r} in mask/ (filter keys: {have})")
        subset = set(filter_names[filter_key])
        unknown = sorted(subset - set(all_demos))
        if unknown:
            raise SourceError(
                f"{src}: mask/{filter_key} names {unknown[0]!r}, which is not in data"
            )
        demos = [d for d in all_demos if d in subset]
        if not demos:
            raise SourceError(f"{src}: mask/{filter_key} is empty; nothing to import")

    first = data[demos[0]]
    if "obs" not in first:
        kind = "raw robosuite demo file" if "states" in first else "file without observations"
        raise SourceError(f"{src}: {demos[0]} has no obs group: this is a {kind}; {STATES_TO_OBS}")
    obs_keys = sorted(first["obs"].keys())
    image_keys = [k for k in obs_keys if k.endswith("_image")]
    cams = _select(src, "camera", cameras, image_keys, obs_keys)
    low = _select(
        src, "low-dim", lowdim, [k for k in obs_keys if k not in image_keys + cams], obs_keys
    )
    if both := [k for k in low if k in cams]:
        raise SourceError(f"{src}: obs key {both[0]!r} is given both as a camera and as low-dim")
    if "action" in cams + low:
        raise SourceError(
            f"{src}: obs/action would clash with the actions in data/action; "
            "leave it out with --lowdim"
        )
    if not cams and not low:
        raise SourceError(f"{src}: {demos[0]}/obs has no datasets to import")
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    for key in cams + low:
        ds = first["obs"][key]
        shapes[key] = (tuple(ds.shape[1:]), ds.dtype)
        if key in cams and (len(ds.shape) != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8):
            raise SourceError(
                f"{src}: camera {key} in {demos[0]} is {ds.dtype} {ds.shape}; "
                "expected (T,H,W,3) uint8"
            )
    action_shape: tuple[int, ...] | None = None
    lengths, instructions, reads = [], [], []
    wanted = {k: np.dtype(np.uint8) for k in cams} | {k: np.dtype(np.float32) for k in low}
    for name in demos:
        demo = data[name]
        where = f"{src}: {name}"
        obs = demo.get("obs")
        if not isinstance(obs, h5py.Group):
            raise SourceError(f"{where} has no obs group; {STATES_TO_OBS}")
        actions = demo.get("actions")
        if not isinstance(actions, h5py.Dataset):
            raise SourceError(f"{where} has no 'actions' dataset (keys: {', '.join(demo.keys())})")
        values = np.asarray(actions[()], dtype=np.float64)
        n = values.shape[0] if values.ndim else 0
        if n == 0:
            raise SourceError(f"{where} has zero steps; remove it or filter it out with a mask key")
        if action_shape is None:
            action_shape = tuple(values.shape[1:])
        elif tuple(values.shape[1:]) != action_shape:
            raise SourceError(
                f"{where}: actions are {values.shape[1:]} wide, earlier demos {action_shape}"
            )
        demo_reads = []
        for key, dtype in wanted.items():
            ds = obs.get(key)
            if not isinstance(ds, h5py.Dataset):
                have = ", ".join(sorted(obs.keys()))
                raise SourceError(f"{where}: obs/{key} is missing; keys that exist: {have}")
            shape, ds_dtype = ds.shape, ds.dtype
            if shape[0] != n:
                raise SourceError(f"{where}: obs/{key} has {shape[0]} steps but actions has {n}")
            if tuple(shape[1:]) != shapes[key][0]:
                raise SourceError(
                    f"{where}: obs/{key} rows are {shape[1:]}, in {demos[0]} {shapes[key][0]}"
                )
            if key in cams and ds_dtype != np.uint8:
                raise SourceError(f"{where}: camera {key} is {ds_dtype}; expected uint8")
            demo_reads.append(_read_plan(key, ds, dtype))
        bad = ~np.isfinite(values)
        if bad.any():
            step = int(np.argwhere(bad)[0][0])
            raise SourceError(f"{where}: actions contain NaN or inf (first at step {step})")
        lengths.append(n)
        reads.append(demo_reads)
        instructions.append(_instruction(src, demo))
    position = {d: i for i, d in enumerate(demos)}
    filters = {
        k: [position[d] for d in demo_order(v) if d in position] for k, v in filter_names.items()
    }
    env_args = (
        _json_attr(src, "data.attrs['env_args']", data.attrs["env_args"])
        if "env_args" in data.attrs
        else None
    )
    assert action_shape is not None
    return _Plan(
        demos,
        lengths,
        reads,
        cams,
        low,
        shapes,
        action_shape,
        instructions,
        filters,
        env_args,
    )


def _read_plan(key: str, ds: h5py.Dataset, dtype: np.dtype) -> _Read:
    if ds.dtype == dtype and ds.compression is None:
        return _Read(key, True, 0)
    row_bytes = max(1, int(np.prod(ds.shape[1:])) * ds.dtype.itemsize)
    block = max(1, BLOCK_BYTES // row_bytes)
    if ds.chunks:  # whole HDF5 chunks per read: each compressed chunk is decoded once
        block = max(ds.chunks[0], block // ds.chunks[0] * ds.chunks[0])
    return _Read(key, False, block)


def _copy(writer: StoreWriter, read: _Read, ds: h5py.Dataset, n: int, dtype: np.dtype) -> None:
    """Stream one dataset into the store: HDF5 reads (and casts) straight into shard buffers."""
    if read.direct:

        def read_into(dest: np.ndarray, start: int, stop: int) -> None:
            ds.read_direct(dest, np.s_[start:stop])

        writer.fill(read.key, n, read_into)
        return
    for start in range(0, n, read.block):
        writer.append(read.key, np.asarray(ds[start : start + read.block], dtype=dtype))


def import_source(
    cfg: Hdf5SourceConfig,
    out: str | Path,
    *,
    inputs: Sequence[Path] | None = None,
    force: bool = False,
    progress: bool = False,
) -> Hdf5ImportReport:
    """Import a robomimic / RoboCasa HDF5 file into an 'imported' store at `out`.

    The importer shape every source kind shares (`pipeline.sources.import_source`): the
    source's config section, its input (`inputs`, default `cfg.path`), the output path.
    Cameras keep their obs key names and stay uint8 as stored; low-dim observations and
    actions become float32 (the documented cast). Raises SourceError / StoreError on bad input,
    in which case nothing is written.
    """
    if inputs is not None and len(inputs) != 1:
        raise SourceError(f"an HDF5 source is one file; got {len(inputs)} inputs")
    src, out = Path(inputs[0] if inputs else cfg.path), Path(out)
    if out.exists() and not force:
        raise StoreError(f"{out}: already exists; pass --force to replace it")
    with _open(src) as f, contextlib.closing(BackgroundDigests([src], str(src))) as digest:
        plan = _plan(src, f, cfg.cameras, cfg.lowdim, cfg.filter_key)
        data = f["data"]
        report = Hdf5ImportReport(cameras=plan.cameras, lowdim=plan.lowdim)
        with StoreWriter(out, "imported", force=force, storage=cfg.storage) as writer:
            for key in plan.cameras:
                writer.add_array(key, plan.shapes[key][0], np.uint8)
            for key in plan.lowdim:
                writer.add_array(key, plan.shapes[key][0], np.float32)
            writer.add_array("action", plan.action_shape, np.float32)
            bar = tqdm(
                total=sum(plan.lengths),
                unit="frame",
                desc=f"import {src.name}",
                disable=not progress,
            )
            cameras = set(plan.cameras)
            for name, n, reads in zip(plan.demos, plan.lengths, plan.reads, strict=True):
                try:
                    demo = data[name]
                    obs = demo["obs"]
                    for read in reads:
                        dtype = np.dtype(np.uint8 if read.key in cameras else np.float32)
                        _copy(writer, read, obs[read.key], n, dtype)
                    # Checked by the plan (read whole there too): small, so never streamed.
                    writer.append("action", np.asarray(demo["actions"][()], dtype=np.float32))
                except OSError as exc:
                    raise SourceError(
                        f"{src}: {name} cannot be read, truncated or damaged? ({exc})"
                    ) from None
                writer.end_episode()
                bar.update(n)
            bar.close()
            writer.set_meta(schema.EPISODE_NAME, np.array(plan.demos))
            writer.set_meta(schema.EPISODE_INSTRUCTION, np.array(plan.instructions))
            for key, indices in plan.filters.items():
                writer.set_meta(f"{schema.FILTER_PREFIX}{key}", np.asarray(indices, dtype=np.int64))
            source = {
                "kind": "hdf5",
                "path": str(src),
                "sha256": digest.digests()[src.resolve()],
                "env_args": plan.env_args,
                "synthetic": bool(f.attrs.get("synthetic", False)),
            }
            writer.commit(
                schema.provenance(
                    params=to_dict(cfg), source=source, cameras=plan.cameras, lowdim=plan.lowdim
                )
            )
    report.episodes, report.frames = len(plan.demos), sum(plan.lengths)
    return report


def import_hdf5(
    src: str | Path,
    out: str | Path,
    *,
    cameras: list[str] | None = None,
    lowdim: list[str] | None = None,
    filter_key: str | None = None,
    storage: dict[str, Any] | None = None,
    force: bool = False,
    progress: bool = False,
) -> Hdf5ImportReport:
    """`import_source` with the config given as keywords (validated as params.yaml's are);
    `storage` is the source's `storage` section (None: its defaults)."""
    cfg = parse_section(
        Hdf5SourceConfig,
        {
            "kind": "hdf5",
            "path": str(src),
            "cameras": cameras,
            "lowdim": lowdim,
            "filter_key": filter_key,
            "storage": storage,
        },
        "hdf5 import",
    )
    return import_source(cfg, out, force=force, progress=progress)
