"""What an HDF5 import will write, decided and checked before the first frame is written.

Everything that can be checked without reading images is checked here, across every demo
(keys present, row shapes, dtypes, lengths, actions), so bad input fails fast and nothing is
written; the import (`importer.py`) then only streams the data the plan names. How each
dataset will be read (straight into the store's buffers, or in blocks of whole HDF5 chunks)
is found out here too, once: each h5py property costs tens of microseconds.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline.config import Hdf5SourceConfig
from pipeline.errors import SourceError
from pipeline.sources.hdf5 import access as h5
from pipeline.sources.hdf5 import layout

log = logging.getLogger(__name__)

BLOCK_BYTES = 8 * 2**20  # read this much of a compressed dataset at a time

Shapes = dict[str, tuple[tuple[int, ...], np.dtype]]  # obs key -> (row shape, stored dtype)
Read = tuple[bool, int]  # (read straight into the shard buffer, rows per read otherwise)


@dataclass(frozen=True)
class Plan:
    """What will be imported: validated before anything is written. Keys are the store's
    array names; `paths` maps each to its obs path where the two differ (a dataset inside an
    obs group, see `layout.stored_name`)."""

    demos: list[str]
    lengths: list[int]
    cameras: list[str]
    lowdim: list[str]  # vectors (rows of at most one dimension)
    maps: list[str]  # per-frame maps (rows of two or more dimensions)
    shapes: Shapes
    action_shape: tuple[int, ...]
    instructions: list[str]
    filters: dict[str, list[int]]  # filter key -> indices into demos
    filter_report: dict[str, dict[str, Any]]
    env_args: Any
    reads: list[dict[str, Read]] = field(default_factory=list)  # per demo, per array
    paths: dict[str, str] = field(default_factory=dict)  # array name -> obs path
    notes: list[str] = field(default_factory=list)  # warnings, logged and recorded

    def path(self, key: str) -> str:
        return self.paths.get(key, key)


@dataclass
class _Keys:
    """The obs keys (paths below obs/) chosen in the first demo, and what was left out."""

    cams: list[str]
    low: list[str]
    shapes: Shapes  # by obs path
    skipped: list[str]  # groups directly under obs/ that are not imported
    notes: list[str]


def plan_import(src: Path, f: h5py.File, cfg: Hdf5SourceConfig) -> Plan:
    data = layout.data_group(src, f)
    all_demos = layout.demo_order(h5.keys(src, data))
    if not all_demos:
        raise SourceError(f"{src}: 'data' has no demo_N groups")
    demos, filter_names = layout.filters(src, f, all_demos, cfg.filter_key)
    groups = layout.demo_groups(src, data, demos)
    keys = _keys(src, demos[0], groups[0], cfg)
    names = _names(src, keys.cams + keys.low)
    action_shape, reads = _check_demos(src, demos, groups, keys, names)
    lengths = [layout.actions(src, g).shape[0] for g in groups]
    filters, filter_report, notes = layout.filter_indices(filter_names, demos, all_demos)
    if cfg.filter_key is None:
        notes += _total_note(src, data, sum(lengths))
    notes = keys.notes + notes
    for note in notes:
        log.warning("%s: %s", src, note)
    shapes = {names[k]: v for k, v in keys.shapes.items()}
    return Plan(
        demos=demos,
        lengths=lengths,
        cameras=[names[k] for k in keys.cams],
        lowdim=[names[k] for k in keys.low if len(keys.shapes[k][0]) <= 1],
        maps=[names[k] for k in keys.low if len(keys.shapes[k][0]) > 1],
        shapes=shapes,
        action_shape=action_shape,
        instructions=layout.instructions(src, data, groups),
        filters=filters,
        filter_report=filter_report,
        env_args=h5.json_attr(src, data, "env_args"),
        reads=reads,
        paths={name: path for path, name in names.items() if name != path},
        notes=notes,
    )


def _total_note(src: Path, data: h5py.Group, steps: int) -> list[str]:
    """robomimic's (and Isaac Lab's) `total` attribute is the number of steps, but writers
    that add or drop demos leave it stale; the demos' own lengths are what is imported."""
    try:  # not used: unreadable, it is no reason to refuse the file
        with h5.reading(src, "data.attrs['total']"):
            total = data.attrs.get("total")
    except SourceError:
        return []
    if isinstance(total, np.ndarray) and total.size == 1:
        total = total.reshape(()).item()
    if isinstance(total, bool | np.bool_) or not isinstance(total, int | np.integer):
        return []
    if int(total) == steps:
        return []
    return [f"data.attrs['total'] is {int(total)} but the demos hold {steps} steps; ignored"]


def _listing(src: Path, obs: h5py.Group, found: dict[str, h5py.Dataset], groups: list[str]) -> str:
    """The keys that exist, for a message: datasets, then the paths of those inside groups."""
    nested, more = layout.nested_datasets(src, obs, groups)
    return ", ".join([*found, *nested, *(["..."] if more else [])]) or "none"


def _select(
    src: Path,
    what: str,
    asked: list[str] | None,
    default: list[str],
    where: tuple[str, h5py.Group, list[str]],
    found: dict[str, h5py.Dataset],
) -> list[str]:
    """The keys `asked` for (or `default`), each found in the first demo; a path through obs
    groups (`datagen_info/eef_pose/tcp`) is looked up and added to `found`."""
    if asked is None:
        return default
    name, obs, groups = where
    for key in dict.fromkeys(asked):
        if key in found:
            continue
        parts = key.split("/")
        if len(parts) > 1 and all(p not in ("", ".", "..") for p in parts):
            ds = h5.dataset_at(src, obs, key, f"{what} observation")
            if ds is not None:
                found[key] = ds
                continue
        if key in groups:
            nested, _ = layout.nested_datasets(src, obs, [key])
            inside = f", e.g. {nested[0]}" if nested else ""
            raise SourceError(
                f"{src}: obs/{key} in {name} is a group; name a dataset inside it{inside}"
            )
        raise SourceError(
            f"{src}: {what} key {key!r} is not in obs; keys that exist: "
            f"{_listing(src, obs, found, groups)}"
        )
    return list(dict.fromkeys(asked))


def _keys(src: Path, name: str, first: h5py.Group, cfg: Hdf5SourceConfig) -> _Keys:
    """The cameras and low-dim keys to import, chosen in the first demo, and their rows.

    Groups under obs/ (Isaac Lab Mimic's `datagen_info`) are not taken by default: a warning
    names them, and a dataset inside one is imported when `--lowdim` (or `--camera`) names
    its path. A key named as a camera (`*_image`, `*_rgb`) whose data is not RGB is refused
    rather than taken as a map, unless `--lowdim` names it."""
    obs, found, groups = layout.observations(src, name, first)
    obs_keys = list(found)
    image_keys = [k for k in obs_keys if layout.is_camera(found[k])]
    where = (name, obs, groups)
    cams = _select(src, "camera", cfg.cameras, image_keys, where, found)
    rest = [k for k in obs_keys if k not in image_keys + cams]
    if cfg.lowdim is None:
        for key in rest:
            if layout.named_as_camera(key):
                ds = found[key]
                raise SourceError(
                    f"{src}: obs/{key} in {name} is named as a camera but is {ds.dtype} "
                    f"{ds.shape}, not RGB uint8 (T,H,W,3): convert it (RGBA: drop the alpha "
                    "channel), or choose the keys to import with --lowdim (naming it there "
                    "imports it as it is)"
                )
    low = _select(src, "low-dim", cfg.lowdim, rest, where, found)
    if both := [k for k in low if k in cams]:
        raise SourceError(f"{src}: obs key {both[0]!r} is given both as a camera and as low-dim")
    if "action" in cams + low:
        raise SourceError(
            f"{src}: obs/action would clash with the actions in data/action; "
            "leave it out with --lowdim"
        )
    if not cams and not low:
        raise SourceError(f"{src}: {name}/obs has no datasets to import")
    shapes: Shapes = {}
    for key in cams + low:
        ds = found[key]
        if key in cams and not layout.is_camera(ds):
            raise SourceError(
                f"{src}: camera {key} in {name} is {ds.dtype} {ds.shape}; expected (T,H,W,3) uint8"
            )
        h5.numeric(src, ds, f"observation {key}")
        shapes[key] = (tuple(ds.shape[1:]), layout.stored_dtype(ds.dtype))
    notes = []
    if groups and cfg.lowdim is None:
        nested, more = layout.nested_datasets(src, obs, groups)
        count = f"{len(nested)}{' or more' if more else ''} datasets inside"
        how = ""
        if nested:
            example = nested[0]
            how = (
                f"; to import one, name its path with --lowdim: {example} is stored as "
                f"{layout.stored_name(example)}"
            )
        notes.append(f"{name}/obs: groups not imported: {', '.join(groups)} ({count}){how}")
    return _Keys(cams, low, shapes, groups, notes)


def _names(src: Path, keys: list[str]) -> dict[str, str]:
    """Each obs path's array name in the store; two paths may not give one name."""
    names: dict[str, str] = {}
    for key in keys:
        name = layout.stored_name(key)
        if clash := [k for k, n in names.items() if n == name]:
            raise SourceError(
                f"{src}: obs/{clash[0]} and obs/{key} would both be stored as data/{name}; "
                "leave one out with --lowdim"
            )
        names[key] = name
    return names


def _check_demos(
    src: Path,
    demos: list[str],
    groups: list[h5py.Group],
    keys: _Keys,
    names: dict[str, str],
) -> tuple[tuple[int, ...], list[dict[str, Read]]]:
    """Every demo has every key, of the first demo's row shape, as long as its actions, and
    no dataset where the first demo has a group it leaves out; and how each of its datasets
    will be read (by array name; the actions as `action`)."""
    cams, shapes = keys.cams, keys.shapes
    action_shape: tuple[int, ...] | None = None
    reads: list[dict[str, Read]] = []
    for name, demo in zip(demos, groups, strict=True):
        where = f"{src}: {name}"
        obs = h5.group(src, demo, "obs", "obs")
        if obs is None:
            raise SourceError(f"{where} has no obs group; {layout.STATES_TO_OBS}")
        actions = layout.actions(src, demo)
        n = actions.shape[0]
        if n == 0:
            raise SourceError(f"{where} has zero steps; remove it or filter it out with a mask key")
        if action_shape is None:
            action_shape = tuple(actions.shape[1:])
        elif tuple(actions.shape[1:]) != action_shape:
            raise SourceError(
                f"{where}: actions are {actions.shape[1:]} wide, earlier demos {action_shape}"
            )
        for key in keys.skipped:
            if _is_dataset(src, obs, key):
                raise SourceError(
                    f"{where}: obs/{key} is a dataset, but a group in {demos[0]}; export the "
                    "file again with one layout for every demo"
                )
        demo_reads: dict[str, Read] = {}
        for key in cams + keys.low:
            ds = h5.dataset_at(src, obs, key, "observation")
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
            if key not in cams and layout.stored_dtype(ds.dtype) != shapes[key][1]:
                raise SourceError(
                    f"{where}: obs/{key} is {ds.dtype}, in {demos[0]} {shapes[key][1]}"
                )
            demo_reads[names[key]] = _read_plan(ds, shapes[key][1])
        demo_reads["action"] = _read_plan(actions, np.dtype(np.float32))
        reads.append(demo_reads)
    assert action_shape is not None
    return action_shape, reads


def _is_dataset(src: Path, obs: h5py.Group, key: str) -> bool:
    """Whether obs/key is a dataset; what cannot be read counts as not (it is not imported)."""
    try:
        return isinstance(h5.node(src, obs, key), h5py.Dataset)
    except SourceError:
        return False


def _read_plan(ds: h5py.Dataset, dtype: np.dtype) -> Read:
    if ds.dtype == dtype and ds.compression is None:
        return True, 0
    row_bytes = max(1, int(np.prod(ds.shape[1:])) * ds.dtype.itemsize)
    block = max(1, BLOCK_BYTES // row_bytes)
    if ds.chunks:  # whole HDF5 chunks per read: each compressed chunk is decoded once
        block = max(ds.chunks[0], block // ds.chunks[0] * ds.chunks[0])
    return False, block
