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
    """What will be imported: validated before anything is written."""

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
    reads: list[dict[str, Read]] = field(default_factory=list)  # per demo, per obs key


def plan_import(src: Path, f: h5py.File, cfg: Hdf5SourceConfig) -> Plan:
    data = layout.data_group(src, f)
    all_demos = layout.demo_order(h5.keys(src, data))
    if not all_demos:
        raise SourceError(f"{src}: 'data' has no demo_N groups")
    demos, filter_names = layout.filters(src, f, all_demos, cfg.filter_key)
    groups = layout.demo_groups(src, data, demos)
    cams, low, shapes = _keys(src, demos[0], groups[0], cfg)
    action_shape, reads = _check_demos(src, demos, groups, cams, low, shapes)
    lengths = [layout.actions(src, g).shape[0] for g in groups]
    filters, filter_report, notes = layout.filter_indices(filter_names, demos, all_demos)
    for note in notes:
        log.warning("%s: %s", src, note)
    return Plan(
        demos=demos,
        lengths=lengths,
        cameras=cams,
        lowdim=[k for k in low if len(shapes[k][0]) <= 1],
        maps=[k for k in low if len(shapes[k][0]) > 1],
        shapes=shapes,
        action_shape=action_shape,
        instructions=layout.instructions(src, data, groups),
        filters=filters,
        filter_report=filter_report,
        env_args=h5.json_attr(src, data, "env_args"),
        reads=reads,
    )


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


def _keys(
    src: Path, name: str, first: h5py.Group, cfg: Hdf5SourceConfig
) -> tuple[list[str], list[str], Shapes]:
    """The cameras and low-dim keys to import, chosen in the first demo, and their rows."""
    first_ds = layout.observations(src, name, first)
    obs_keys = list(first_ds)
    image_keys = [k for k in obs_keys if layout.is_camera(first_ds[k])]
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
        raise SourceError(f"{src}: {name}/obs has no datasets to import")
    shapes: Shapes = {}
    for key in cams + low:
        ds = first_ds[key]
        if key in cams and not layout.is_camera(ds):
            raise SourceError(
                f"{src}: camera {key} in {name} is {ds.dtype} {ds.shape}; expected (T,H,W,3) uint8"
            )
        h5.numeric(src, ds, f"observation {key}")
        shapes[key] = (tuple(ds.shape[1:]), layout.stored_dtype(ds.dtype))
    return cams, low, shapes


def _check_demos(
    src: Path,
    demos: list[str],
    groups: list[h5py.Group],
    cams: list[str],
    low: list[str],
    shapes: Shapes,
) -> tuple[tuple[int, ...], list[dict[str, Read]]]:
    """Every demo has every key, of the first demo's row shape, as long as its actions; and
    how each of its datasets will be read."""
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
        demo_reads: dict[str, Read] = {}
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
            if key not in cams and layout.stored_dtype(ds.dtype) != shapes[key][1]:
                raise SourceError(
                    f"{where}: obs/{key} is {ds.dtype}, in {demos[0]} {shapes[key][1]}"
                )
            demo_reads[key] = _read_plan(ds, shapes[key][1])
        demo_reads["actions"] = _read_plan(actions, np.dtype(np.float32))
        reads.append(demo_reads)
    assert action_shape is not None
    return action_shape, reads


def _read_plan(ds: h5py.Dataset, dtype: np.dtype) -> Read:
    if ds.dtype == dtype and ds.compression is None:
        return True, 0
    row_bytes = max(1, int(np.prod(ds.shape[1:])) * ds.dtype.itemsize)
    block = max(1, BLOCK_BYTES // row_bytes)
    if ds.chunks:  # whole HDF5 chunks per read: each compressed chunk is decoded once
        block = max(ds.chunks[0], block // ds.chunks[0] * ds.chunks[0])
    return False, block
