"""robomimic-schema HDF5 files (RoboCasa's, robosuite's, LIBERO's): import into a store.

Layout read (robomimic's documented dataset structure): `data/demo_N/{actions, obs/<key>}`,
`data.attrs["env_args"]` (JSON), `demo.attrs["ep_meta"]` (RoboCasa: JSON with `lang`), or
`data.attrs["problem_info"]` (LIBERO: JSON with `language_instruction`), `mask/<filter key>`
(demo names). Observations are recognised by their data, not their names: a uint8
(T, H, W, 3) array is a camera (RoboCasa's `*_image`, LIBERO's `*_rgb`), any other array of
numbers is a low-dim vector or a per-frame map (robosuite's `<camera>_depth`,
`<camera>_segmentation_*`), kept as integers when it holds integers. Everything that can be
checked without reading images is checked before the first frame is written, so bad input
fails fast; images are then streamed in blocks, so memory stays bounded whatever the file's
size. Every access to the file goes through `hdf5_access`, which names what it found when it
is not what the layout needs.
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from pipeline import schema
from pipeline.config import Hdf5SourceConfig, parse_section, to_dict
from pipeline.errors import SourceError
from pipeline.sources import hdf5_access as h5
from pipeline.sources.digest import BackgroundDigests
from pipeline.sources.nonfinite import NonFinite
from pipeline.store import StoreWriter
from pipeline.store.outputs import check_output

log = logging.getLogger(__name__)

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
    maps: list[str] = field(default_factory=list)
    nonfinite: dict[str, int] = field(default_factory=dict)  # values stored (on_nonfinite: keep)
    filters: dict[str, dict[str, Any]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> str:
        extra = f", {sum(self.nonfinite.values())} non-finite values kept" if self.nonfinite else ""
        return f"{self.episodes} episodes, {self.frames} frames{extra}"


@dataclass(frozen=True)
class _Plan:
    """What will be imported: validated before anything is written."""

    demos: list[str]
    lengths: list[int]
    cameras: list[str]
    lowdim: list[str]  # vectors (rows of at most one dimension)
    maps: list[str]  # per-frame maps (rows of two or more dimensions)
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]]  # obs key -> (row shape, stored dtype)
    action_shape: tuple[int, ...]
    instructions: list[str]
    filters: dict[str, list[int]]  # filter key -> indices into demos
    filter_report: dict[str, dict[str, Any]]
    env_args: Any
    # Per demo, per obs key: (read straight into the shard buffer, rows per read otherwise),
    # found out once here: each h5py property costs tens of microseconds.
    reads: list[dict[str, tuple[bool, int]]] = field(default_factory=list)


def demo_order(names: Sequence[str]) -> list[str]:
    """Demo groups in numeric order (demo_2 before demo_10); other names are not demos."""
    demos = [(int(m.group(1)), n) for n in names if (m := DEMO_RE.fullmatch(n))]
    return [n for _, n in sorted(demos)]


def is_camera(ds: h5py.Dataset) -> bool:
    """A camera is recognised by its data: uint8 (T, H, W, 3), whatever its key's suffix."""
    return ds.dtype == np.uint8 and ds.ndim == 4 and ds.shape[-1] == 3


def stored_dtype(dtype: np.dtype) -> np.dtype:
    """Floats become float32 (the documented cast); integers and booleans keep their type,
    so segmentation ids stay ids."""
    return np.dtype(np.float32) if dtype.kind == "f" else np.dtype(dtype).newbyteorder("=")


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


def _filters(
    src: Path, f: h5py.File, all_demos: list[str], filter_key: str | None
) -> tuple[list[str], dict[str, list[str]]]:
    """The demos to import and every filter key's names."""
    masks = h5.group(src, f, "mask", "filter keys (mask)")
    filter_names: dict[str, list[str]] = {}
    if masks is not None:
        for key in h5.keys(src, masks):
            ds = h5.dataset(src, masks, key, f"filter key {key}")
            assert ds is not None
            filter_names[key] = h5.names(src, ds)
    if filter_key is None:
        return all_demos, filter_names
    if filter_key not in filter_names:
        have = ", ".join(filter_names) or "none"
        raise SourceError(f"{src}: no filter key {filter_key!r} in mask/ (filter keys: {have})")
    subset = set(filter_names[filter_key])
    unknown = sorted(subset - set(all_demos))
    if unknown:
        raise SourceError(f"{src}: mask/{filter_key} names {unknown[0]!r}, which is not in data")
    demos = [d for d in all_demos if d in subset]
    if not demos:
        raise SourceError(f"{src}: mask/{filter_key} is empty; nothing to import")
    return demos, filter_names


def _filter_indices(
    filter_names: dict[str, list[str]], demos: list[str], all_demos: list[str]
) -> tuple[dict[str, list[int]], dict[str, dict[str, Any]], list[str]]:
    """Each filter key as indices of imported episodes, and what could not be kept: names
    that are in no data group, and demos that exist but were not imported (--filter-key)."""
    position = {d: i for i, d in enumerate(demos)}
    exist = set(all_demos)
    indices, report, notes = {}, {}, []
    for key, names in filter_names.items():
        unique = list(dict.fromkeys(names))
        indices[key] = [position[d] for d in demo_order(unique) if d in position]
        unknown = [n for n in unique if n not in exist]
        outside = [n for n in unique if n in exist and n not in position]
        report[key] = {"kept": len(indices[key]), "unknown": unknown, "not_imported": len(outside)}
        if unknown:
            more = f" and {len(unknown) - 1} more" if len(unknown) > 1 else ""
            notes.append(
                f"mask/{key}: {len(unknown)} names are not demos in data ({unknown[0]!r}{more}); "
                "left out of meta/filter"
            )
        if outside:
            notes.append(f"mask/{key}: {len(outside)} demos were not imported (--filter-key)")
    return indices, report, notes


def _instructions(src: Path, data: h5py.Group, demos: list[h5py.Group]) -> list[str]:
    """Per demo: RoboCasa's `ep_meta` `lang`, else LIBERO's file-wide `problem_info`."""
    problem = h5.json_attr(src, data, "problem_info")
    default = problem.get("language_instruction", "") if isinstance(problem, dict) else ""
    out = []
    for demo in demos:
        meta = h5.json_attr(src, demo, "ep_meta")
        lang = meta.get("lang") if isinstance(meta, dict) else None
        out.append(str(lang if lang is not None else default or ""))
    return out


def _plan(src: Path, f: h5py.File, cfg: Hdf5SourceConfig) -> _Plan:
    data = h5.group(src, f, "data", "data")
    if data is None:
        raise SourceError(f"{src}: no 'data' group; not a robomimic-schema file")
    all_demos = demo_order(h5.keys(src, data))
    if not all_demos:
        raise SourceError(f"{src}: 'data' has no demo_N groups")
    demos, filter_names = _filters(src, f, all_demos, cfg.filter_key)
    groups = []
    for name in demos:
        g = h5.group(src, data, name, "demo")
        assert g is not None
        groups.append(g)
    first = groups[0]
    first_obs = h5.group(src, first, "obs", "obs")
    if first_obs is None:
        kind = "raw robosuite demo file" if "states" in first else "file without observations"
        raise SourceError(f"{src}: {demos[0]} has no obs group: this is a {kind}; {STATES_TO_OBS}")
    obs_keys = sorted(h5.keys(src, first_obs))
    first_ds = {}
    for key in obs_keys:
        ds = h5.dataset(src, first_obs, key, "observation")
        assert ds is not None
        first_ds[key] = ds
    image_keys = [k for k in obs_keys if is_camera(first_ds[k])]
    cams = _select(src, "camera", cfg.cameras, image_keys, obs_keys)
    rest = [k for k in obs_keys if k not in image_keys + cams]
    low = _select(src, "low-dim", cfg.lowdim, rest, obs_keys)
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
        ds = first_ds[key]
        if key in cams and not is_camera(ds):
            raise SourceError(
                f"{src}: camera {key} in {demos[0]} is {ds.dtype} {ds.shape}; "
                "expected (T,H,W,3) uint8"
            )
        h5.numeric(src, ds, f"observation {key}")
        shapes[key] = (tuple(ds.shape[1:]), stored_dtype(ds.dtype))
    action_shape, reads = _check_demos(src, demos, groups, cams, low, shapes)
    lengths = [_actions(src, g).shape[0] for g in groups]
    filters, filter_report, notes = _filter_indices(filter_names, demos, all_demos)
    for note in notes:
        log.warning("%s: %s", src, note)
    return _Plan(
        demos=demos,
        lengths=lengths,
        cameras=cams,
        lowdim=[k for k in low if len(shapes[k][0]) <= 1],
        maps=[k for k in low if len(shapes[k][0]) > 1],
        shapes=shapes,
        action_shape=action_shape,
        instructions=_instructions(src, data, groups),
        filters=filters,
        filter_report=filter_report,
        env_args=h5.json_attr(src, data, "env_args"),
        reads=reads,
    )


def _actions(src: Path, demo: h5py.Group) -> h5py.Dataset:
    ds = h5.dataset(src, demo, "actions", "actions")
    if ds is None:
        have = ", ".join(h5.keys(src, demo))
        raise SourceError(f"{src}: {demo.name} has no 'actions' dataset (keys: {have})")
    h5.numeric(src, ds, "actions")
    if ds.ndim != 2:
        raise SourceError(f"{src}: {ds.name} is {ds.shape}; expected (T, action dimensions)")
    return ds


def _check_demos(
    src: Path,
    demos: list[str],
    groups: list[h5py.Group],
    cams: list[str],
    low: list[str],
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]],
) -> tuple[tuple[int, ...], list[dict[str, tuple[bool, int]]]]:
    """Every demo has every key, of the first demo's row shape, as long as its actions; and
    how each of its datasets will be read."""
    action_shape: tuple[int, ...] | None = None
    reads: list[dict[str, tuple[bool, int]]] = []
    for name, demo in zip(demos, groups, strict=True):
        where = f"{src}: {name}"
        obs = h5.group(src, demo, "obs", "obs")
        if obs is None:
            raise SourceError(f"{where} has no obs group; {STATES_TO_OBS}")
        actions = _actions(src, demo)
        demo_reads: dict[str, tuple[bool, int]] = {}
        n = actions.shape[0]
        if n == 0:
            raise SourceError(f"{where} has zero steps; remove it or filter it out with a mask key")
        if action_shape is None:
            action_shape = tuple(actions.shape[1:])
        elif tuple(actions.shape[1:]) != action_shape:
            raise SourceError(
                f"{where}: actions are {actions.shape[1:]} wide, earlier demos {action_shape}"
            )
        for key in cams + low:
            ds = h5.dataset(src, obs, key, "observation")
            if ds is None:
                have = ", ".join(sorted(h5.keys(src, obs)))
                raise SourceError(f"{where}: obs/{key} is missing; keys that exist: {have}")
            h5.numeric(src, ds, f"observation {key}")
            if ds.shape[0] != n:
                raise SourceError(f"{where}: obs/{key} has {ds.shape[0]} steps but actions has {n}")
            if tuple(ds.shape[1:]) != shapes[key][0]:
                raise SourceError(
                    f"{where}: obs/{key} rows are {ds.shape[1:]}, in {demos[0]} {shapes[key][0]}"
                )
            if key in cams and ds.dtype != np.uint8:
                raise SourceError(f"{where}: camera {key} is {ds.dtype}; expected uint8")
            if key not in cams and stored_dtype(ds.dtype) != shapes[key][1]:
                raise SourceError(
                    f"{where}: obs/{key} is {ds.dtype}, in {demos[0]} {shapes[key][1]}"
                )
            demo_reads[key] = _read_plan(ds, shapes[key][1])
        demo_reads["actions"] = _read_plan(actions, np.dtype(np.float32))
        reads.append(demo_reads)
    assert action_shape is not None
    return action_shape, reads


def _read_plan(ds: h5py.Dataset, dtype: np.dtype) -> tuple[bool, int]:
    if ds.dtype == dtype and ds.compression is None:
        return True, 0
    row_bytes = max(1, int(np.prod(ds.shape[1:])) * ds.dtype.itemsize)
    block = max(1, BLOCK_BYTES // row_bytes)
    if ds.chunks:  # whole HDF5 chunks per read: each compressed chunk is decoded once
        block = max(ds.chunks[0], block // ds.chunks[0] * ds.chunks[0])
    return False, block


def _copy(
    writer: StoreWriter,
    name: str,
    ds: h5py.Dataset,
    n: int,
    dtype: np.dtype,
    read: tuple[bool, int],
    check: Callable[[np.ndarray, int], None],
) -> None:
    """Stream one dataset into the store: HDF5 reads (and casts) straight into shard buffers;
    `check(rows, first_step)` sees every block as it will be stored."""
    direct, block = read
    if direct:

        def read_into(dest: np.ndarray, start: int, stop: int) -> None:
            ds.read_direct(dest, np.s_[start:stop])
            check(dest, start)

        writer.fill(name, n, read_into)
        return
    for start in range(0, n, block):
        with np.errstate(over="ignore"):  # beyond float32's range: inf, which `check` reports
            rows = np.asarray(ds[start : start + block], dtype=dtype)
        check(rows, start)
        writer.append(name, rows)


def import_source(
    cfg: Hdf5SourceConfig,
    out: str | Path,
    *,
    inputs: Sequence[Path] | None = None,
    force: bool = False,
    progress: bool = False,
) -> Hdf5ImportReport:
    """Import a robomimic / RoboCasa / LIBERO HDF5 file into an 'imported' store at `out`.

    The importer shape every source kind shares (`pipeline.sources.import_source`): the
    source's config section, its input (`inputs`, default `cfg.path`), the output path.
    Cameras keep their obs key names and stay uint8 as stored; low-dim observations, maps and
    actions become float32 where they hold floats and keep their integer type otherwise.
    Raises SourceError / StoreError on bad input, in which case nothing is written.
    """
    if inputs is not None and len(inputs) != 1:
        raise SourceError(f"an HDF5 source is one file; got {len(inputs)} inputs")
    src, out = Path(inputs[0] if inputs else cfg.path), Path(out)
    check_output(out, inputs=[src], force=force)
    with h5.open_file(src) as f, contextlib.closing(BackgroundDigests([src], str(src))) as digest:
        with h5.reading(src, "the file's layout"):
            plan = _plan(src, f, cfg)
        report = Hdf5ImportReport(
            cameras=plan.cameras, lowdim=plan.lowdim, maps=plan.maps, filters=plan.filter_report
        )
        finite = NonFinite(cfg.on_nonfinite)
        with StoreWriter(out, "imported", force=force, inputs=[src], storage=cfg.storage) as writer:
            _write_demos(src, f, plan, writer, finite, progress)
            report.nonfinite = finite.report()
            report.warnings = [
                f"mask/{k}: {len(v['unknown'])} names not in data"
                for k, v in plan.filter_report.items()
                if v["unknown"]
            ]
            source = {
                "kind": "hdf5",
                "path": str(src),
                "sha256": digest.digests()[src.resolve()],
                "env_args": plan.env_args,
                "synthetic": _synthetic(src, f),
            }
            writer.commit(
                schema.provenance(
                    params=to_dict(cfg),
                    source=source,
                    cameras=plan.cameras,
                    lowdim=plan.lowdim,
                    maps=plan.maps,
                    import_report={
                        k: v
                        for k, v in asdict(report).items()
                        if k in ("nonfinite", "filters", "warnings")
                    },
                )
            )
    report.episodes, report.frames = len(plan.demos), sum(plan.lengths)
    return report


def _no_check(rows: np.ndarray, start: int) -> None:
    """Camera frames: uint8, nothing to check."""


def _synthetic(src: Path, f: h5py.File) -> bool:
    with h5.reading(src, "/.attrs['synthetic']"):
        return bool(f.attrs.get("synthetic", False))


def _write_demos(
    src: Path,
    f: h5py.File,
    plan: _Plan,
    writer: StoreWriter,
    finite: NonFinite,
    progress: bool,
) -> None:
    for key in plan.cameras:
        writer.add_array(key, plan.shapes[key][0], np.uint8)
    for key in plan.lowdim + plan.maps:
        writer.add_array(key, plan.shapes[key][0], plan.shapes[key][1])
    writer.add_array("action", plan.action_shape, np.float32)
    bar = tqdm(
        total=sum(plan.lengths), unit="frame", desc=f"import {src.name}", disable=not progress
    )
    data = f["data"]
    with bar:  # closed before an error is printed, so the message starts its own line
        for name, n, reads in zip(plan.demos, plan.lengths, plan.reads, strict=True):
            _write_demo(src, data[name], name, n, reads, plan, writer, finite)
            writer.end_episode()
            bar.update(n)
    writer.set_meta(schema.EPISODE_NAME, np.array(plan.demos))
    writer.set_meta(schema.EPISODE_INSTRUCTION, np.array(plan.instructions))
    for key, indices in plan.filters.items():
        writer.set_meta(f"{schema.FILTER_PREFIX}{key}", np.asarray(indices, dtype=np.int64))


def _write_demo(
    src: Path,
    demo: h5py.Group,
    name: str,
    n: int,
    reads: dict[str, tuple[bool, int]],
    plan: _Plan,
    writer: StoreWriter,
    finite: NonFinite,
) -> None:
    def check(label: str) -> Callable[[np.ndarray, int], None]:
        def run(rows: np.ndarray, start: int) -> None:
            finite.check(label, rows, lambda row: f"{src}: {name} step {start + row}")

        return run

    with h5.reading(src, name):
        obs = demo["obs"]
        for key in plan.cameras:
            _copy(writer, key, obs[key], n, np.dtype(np.uint8), reads[key], _no_check)
        for key in plan.lowdim + plan.maps:
            dtype = plan.shapes[key][1]
            _copy(writer, key, obs[key], n, dtype, reads[key], check(f"obs/{key}"))
        actions = demo["actions"]
        f32 = np.dtype(np.float32)
        _copy(writer, "action", actions, n, f32, reads["actions"], check("actions"))


def import_hdf5(
    src: str | Path,
    out: str | Path,
    *,
    cameras: list[str] | None = None,
    lowdim: list[str] | None = None,
    filter_key: str | None = None,
    on_nonfinite: str = "fail",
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
            "on_nonfinite": on_nonfinite,
            "storage": storage,
        },
        "hdf5 import",
    )
    return import_source(cfg, out, force=force, progress=progress)
