"""`s2 export DATASET --to robomimic OUT.hdf5`: robomimic's (and RoboCasa's) HDF5 schema.

What robomimic's `SequenceDataset` reads: `data/<demo>` groups whose names sort by the number
after `demo_`, each with `attrs["num_samples"]`, `obs/<key>` (T, ...) per observation key and
`actions` (T, D); `data.attrs["env_args"]` (JSON) and `data.attrs["total"]`; `mask/<key>`
(demo names as bytes) for `filter_by_attribute`. The export writes, per demo:

- `obs/<camera>_mask` and `obs/<camera>_depth`, (T, H, W, 1) float16 in [0, 1]: two keys, not
  one `<camera>_spatial_semantic`, because robomimic gives each key one modality and processes
  it by that: both fit its `depth` modality as they are ((H, W, 1) in [0, 1], moved to (1, H,
  W)), and a config then names mask only, depth only or both (the method's baselines) with no
  code; robosuite names depth `<camera>_depth` already. A two-channel key fits neither `rgb`
  (3 channels, / 255) nor `depth`.
- `obs/<camera>` (T, H, W, 3) uint8: the RGB frames (`rgb` modality), unless `rgb` is off;
- `obs/<lowdim>` as the dataset holds them, `actions` (T, D), and `rewards` (zeros) and
  `dones` (1 at the last step), which robomimic's default `train.dataset_keys` name;
- `attrs["ep_meta"]` JSON with `lang`, the instruction (RoboCasa's place for it).

Demos keep their names when every episode is named `demo_<n>` in that order (an HDF5 import);
otherwise they are `demo_0`, `demo_1`, ... and `attrs["episode_name"]` keeps the original.
`env_args` says the recording's environment is not known (`type` null, `env_name` the
variant): robomimic trains from the file, but rollouts need the real simulator's arguments.
"""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline import schema
from pipeline.errors import StoreError, write_failure
from pipeline.exports.common import (
    FORMAT_ATTR,
    ExportReport,
    ExportSource,
    export_attr,
    is_export_attr,
    open_dataset,
)
from pipeline.store.outputs import check_output, claim_output

FORMAT = "robomimic"
_DEMO = re.compile(r"demo_(\d+)")


def is_export(path: Path) -> bool:
    """A robomimic export s2-pipeline wrote: an HDF5 file whose root attribute says so."""
    try:
        if not path.is_file():
            return False
        with h5py.File(path, "r") as f:
            return is_export_attr(f.attrs.get(FORMAT_ATTR), FORMAT)
    except (OSError, RuntimeError, ValueError):
        return False


def demo_names(names: list[str]) -> list[str]:
    """Names robomimic sorts into the dataset's order: the episodes' own when they are
    `demo_<n>` with increasing n (unique), else `demo_<i>` by position."""
    nums = [int(m[1]) for n in names if (m := _DEMO.fullmatch(n))]
    if len(nums) == len(names) and all(a < b for a, b in itertools.pairwise(nums)):
        return [f"demo_{n}" for n in nums]
    return [f"demo_{i}" for i in range(len(names))]


def obs_keys(src: ExportSource) -> list[str]:
    keys = []
    for cam in src.cameras:
        keys += [schema.mask_key(cam), schema.depth_key(cam)]
        keys += [cam] if src.imported is not None else []
    return keys + [k for k in src.lowdim if k != "action"]


def _check_names(src: ExportSource) -> None:
    """Observation keys that would collide (a low-dim array named like a camera's mask)."""
    keys = obs_keys(src)
    if dup := sorted({k for k in keys if keys.count(k) > 1}):
        raise StoreError(
            f"{src.dataset.path}: the low-dim array {dup[0]} has the name of a camera's mask, "
            "depth or frames key in robomimic's obs/; a robomimic file cannot hold both"
        )


def export_robomimic(
    dataset: str | Path, out: str | Path, *, force: bool = False, rgb: bool = True
) -> ExportReport:
    """Write `dataset` as a robomimic HDF5 file at `out`."""
    out = Path(out)
    check_output(out, inputs=[dataset], force=force, owned=is_export, what="robomimic export")
    src = open_dataset(dataset, rgb=rgb)
    if src.n_episodes == 0:
        raise StoreError(f"{src.dataset.path}: has no episodes; a robomimic file needs a demo")
    _check_names(src)
    with claim_output(
        out,
        inputs=src.inputs(),
        force=force,
        owned=is_export,
        what="robomimic export",
        suffix=out.suffix,
    ) as claim:
        try:
            _write(src, claim.tmp)
        except (OSError, RuntimeError) as exc:  # h5py's failed writes (a full disk)
            why = write_failure(exc) or str(exc)[:300]
            raise StoreError(
                f"{out}: cannot write the export, so nothing was written: {why}"
            ) from None
        claim.commit()
    return ExportReport(FORMAT, out, src.n_episodes, src.n_frames, [*obs_keys(src), "actions"])


def _write(src: ExportSource, path: Path) -> None:
    ds = src.dataset
    names = ds.episode_names
    demos = demo_names(names)
    instructions = ds.meta_strings(schema.EPISODE_INSTRUCTION)
    with h5py.File(path, "w") as f:
        f.attrs[FORMAT_ATTR] = json.dumps(export_attr(FORMAT, src))
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(_env_args(src))
        data.attrs["total"] = src.n_frames
        for i, episode in enumerate(src.episodes()):
            demo = data.create_group(demos[i])
            n = len(episode["action"])
            demo.attrs["num_samples"] = n
            if instructions[i]:
                demo.attrs["ep_meta"] = json.dumps({"lang": instructions[i]})
            if demos[i] != names[i]:
                demo.attrs["episode_name"] = names[i]
            obs = demo.create_group("obs")
            for cam in src.cameras:
                z = episode[schema.spatial_semantic_key(cam)]
                obs.create_dataset(schema.mask_key(cam), data=z[:, 0, :, :, None])
                obs.create_dataset(schema.depth_key(cam), data=z[:, 1, :, :, None])
                if src.imported is not None:
                    obs.create_dataset(cam, data=episode[cam])
            for key in src.lowdim:
                if key != "action":
                    obs.create_dataset(key, data=episode[key])
            demo.create_dataset("actions", data=episode["action"])
            # robomimic's default `train.dataset_keys` read these too; a dataset has no reward.
            demo.create_dataset("rewards", data=np.zeros(n))
            demo.create_dataset("dones", data=np.r_[np.zeros(n - 1), 1].astype(np.int64))
        for key, indices in ds.filter_keys().items():
            f.create_dataset(f"mask/{key}", data=np.array([demos[j] for j in indices], dtype="S"))


def _env_args(src: ExportSource) -> dict[str, Any]:
    attrs = src.dataset.attrs
    return {
        "env_name": str(attrs.get("variant") or ""),
        "type": None,
        "env_kwargs": {},
        "s2": "exported by s2-pipeline from a spatial-semantic dataset; the environment of "
        "the recording is not known here, so rollouts need its own env_args",
    }
