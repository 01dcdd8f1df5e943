"""The robomimic layout: what its groups, datasets and attributes mean, read one at a time.

Layout read (robomimic's documented dataset structure): `data/demo_N/{actions, obs/<key>}`,
`data.attrs["env_args"]` (JSON), `demo.attrs["ep_meta"]` (RoboCasa: JSON with `lang`), or
`data.attrs["problem_info"]` (LIBERO: JSON with `language_instruction`), `mask/<filter key>`
(demo names). Observations are recognised by their data, not their names: a uint8
(T, H, W, 3) array is a camera (RoboCasa's `*_image`, LIBERO's `*_rgb`), any other array of
numbers is a low-dim vector or a per-frame map (robosuite's `<camera>_depth`,
`<camera>_segmentation_*`), kept as integers when it holds integers.

Kept apart from the plan (`plan.py`: which of these keys an import takes, checked across every
demo) so that what the format says and what an import decides are each read in one place.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline import schema
from pipeline.errors import SourceError
from pipeline.sources.hdf5 import access as h5

DEMO_RE = re.compile(r"demo_(\d+)")
NESTED_LISTED = 50  # datasets inside obs/ groups named in a message, at most
NESTED_DEPTH = 8  # groups deep
NESTED_VISITS = 2000  # groups and datasets looked at
STATES_TO_OBS = (
    "observations must be extracted first, e.g. with robomimic's "
    "scripts/dataset_states_to_obs.py or RoboCasa's scripts/dataset_states_to_obs.py"
)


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


def data_group(src: Path, f: h5py.File) -> h5py.Group:
    data = h5.group(src, f, "data", "data")
    if data is None:
        raise SourceError(f"{src}: no 'data' group; not a robomimic-schema file")
    return data


def demo_groups(src: Path, data: h5py.Group, demos: list[str]) -> list[h5py.Group]:
    groups = []
    for name in demos:
        g = h5.group(src, data, name, "demo")
        assert g is not None
        groups.append(g)
    return groups


def observations(
    src: Path, name: str, demo: h5py.Group
) -> tuple[h5py.Group, dict[str, h5py.Dataset], list[str]]:
    """The first demo's obs group, its datasets by key and the names of the groups beside
    them (Isaac Lab Mimic's `datagen_info`), in key order; a demo without obs is refused."""
    obs = h5.group(src, demo, "obs", "obs")
    if obs is None:
        kind = "raw robosuite demo file" if "states" in demo else "file without observations"
        raise SourceError(f"{src}: {name} has no obs group: this is a {kind}; {STATES_TO_OBS}")
    found, groups = {}, []
    for key in sorted(h5.keys(src, obs)):
        node = h5.node(src, obs, key)
        if isinstance(node, h5py.Group):
            groups.append(key)
        elif node is not None:
            found[key] = node
    return obs, found, groups


def nested_datasets(src: Path, obs: h5py.Group, groups: list[str]) -> tuple[list[str], bool]:
    """Paths below obs/ of the datasets inside `groups` (`datagen_info/eef_pose/tcp`), to name
    in messages: at most NESTED_LISTED of them and NESTED_DEPTH groups deep, and whether more
    were left out. Never an error: what cannot be read inside a group is left out, so that
    nested groups never stand in the way of the keys an import takes."""
    paths: list[str] = []
    more = False
    todo = [(g, 1) for g in reversed(groups)]
    for _ in range(NESTED_VISITS):  # hard links can make cycles: the walk is bounded
        if not todo:
            return paths, more
        path, depth = todo.pop()
        try:
            with h5.reading(src, path):
                node = obs[path]
                if isinstance(node, h5py.Dataset):
                    if len(paths) == NESTED_LISTED:
                        return paths, True
                    paths.append(path)
                elif isinstance(node, h5py.Group):
                    if depth > NESTED_DEPTH:
                        more = True
                        continue
                    todo += [(f"{path}/{k}", depth + 1) for k in sorted(node.keys(), reverse=True)]
        except SourceError:
            more = True
    return paths, True


def stored_name(path: str) -> str:
    """The store's array name for an obs key: the path of a dataset inside obs groups,
    `datagen_info/eef_pose/tcp`, becomes `datagen_info.eef_pose.tcp` (zarr would read each
    '/' as a group); a key directly under obs/ keeps its name."""
    return path.replace("/", ".")


def named_as_camera(key: str) -> bool:
    """`agentview_image`, LIBERO's `eye_in_hand_rgb`: a key that names a camera's frames."""
    return key.endswith(schema.CAMERA_SUFFIXES)


def actions(src: Path, demo: h5py.Group) -> h5py.Dataset:
    ds = h5.dataset(src, demo, "actions", "actions")
    if ds is None:
        have = ", ".join(h5.keys(src, demo))
        raise SourceError(f"{src}: {demo.name} has no 'actions' dataset (keys: {have})")
    h5.numeric(src, ds, "actions")
    if ds.ndim != 2:
        raise SourceError(f"{src}: {ds.name} is {ds.shape}; expected (T, action dimensions)")
    return ds


def filters(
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


def filter_indices(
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


def instructions(src: Path, data: h5py.Group, demos: list[h5py.Group]) -> list[str]:
    """Per demo: RoboCasa's `ep_meta` `lang`, else LIBERO's file-wide `problem_info`."""
    problem = h5.json_attr(src, data, "problem_info")
    default = problem.get("language_instruction", "") if isinstance(problem, dict) else ""
    out = []
    for demo in demos:
        meta = h5.json_attr(src, demo, "ep_meta")
        lang = meta.get("lang") if isinstance(meta, dict) else None
        out.append(str(lang if lang is not None else default or ""))
    return out


def synthetic(src: Path, f: h5py.File) -> bool:
    """Whether the file says it is one of `s2 sample hdf5`'s (its root attribute)."""
    with h5.reading(src, "/.attrs['synthetic']"):
        return bool(f.attrs.get("synthetic", False))
