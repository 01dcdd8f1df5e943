"""The synthetic HDF5 sample: the scooping scene written in RoboCasa's robomimic layout.

Kept apart from the importer (`pipeline.sources.hdf5`) so that editing the synthetic scene does
not invalidate the import of every real source (DVC tracks `pipeline/sources` as the importers'
code). One of two h5py users, with the importer.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline import schema
from pipeline.config import SampleHdf5Config, flag, parse_section
from pipeline.errors import SourceError, StoreError, write_failure
from pipeline.samples import scene
from pipeline.samples.instances import INSTANCES
from pipeline.store.outputs import claim_output

DESCRIPTION = "s2-pipeline synthetic"


def write_sample_hdf5(
    out: str | Path,
    *,
    instance: str = "rice",
    demos: int = 6,
    seed: int = 0,
    frames: int | None = None,
    cameras: Sequence[str] = scene.CAMERAS,
    size: int = 128,
    ground_truth: bool = True,
    compress: bool = False,
    force: bool = False,
) -> Path:
    """Write a synthetic RoboCasa-layout file of bowl-to-bowl scooping (see pipeline.samples.scene).

    Layout as RoboCasa's: three 128x128 cameras under obs/ (`cameras`, `size`), eef pose and
    gripper low-dim keys, 12-D actions, `ep_meta` JSON with `lang` per demo, `env_args`, and
    train/valid filter keys. With `ground_truth`, each camera also gets what robosuite renders
    on request: `<camera>_depth` (T, H, W, 1) float32 metres from the camera and
    `<camera>_segmentation_class` (T, H, W, 1) int32 class ids, whose names are in
    `env_args["env_kwargs"]["segmentation_classes"]["class"]`. Demo i is the expert's episode
    `seed * 1000 + i`: its full length (`frames` None) or exactly `frames` steps.
    Written to a temporary sibling and renamed, so an interrupted run or a full disk leaves
    nothing behind. The numbers are bounded as `SampleHdf5Config` says (the options' names).
    """
    out = Path(out)
    given = {"demos": demos, "seed": seed, "frames": frames, "size": size}
    parse_section(SampleHdf5Config, given, "s2 sample hdf5", label=flag)
    if instance not in INSTANCES:
        raise SourceError(f"{out}: unknown instance {instance!r} (known: {', '.join(INSTANCES)})")
    out.parent.mkdir(parents=True, exist_ok=True)
    opts: dict[str, Any] = {"compression": "gzip", "compression_opts": 4} if compress else {}
    with claim_output(out, force=force, owned=is_sample_hdf5, what="sample file") as claim:
        try:
            _write_file(claim.tmp, instance, demos, seed, frames, cameras, size, ground_truth, opts)
        # h5py raises OSError for a failed write (a full disk, a file size limit) and
        # RuntimeError when it then closes the file.
        except (OSError, RuntimeError) as exc:
            why = write_failure(exc) or str(exc)[:300]
            raise StoreError(
                f"{out}: cannot write the sample file, so nothing was written: {why}"
            ) from None
        claim.commit()
    return out


def _write_file(
    path: Path,
    instance: str,
    demos: int,
    seed: int,
    frames: int | None,
    cameras: Sequence[str],
    size: int,
    ground_truth: bool,
    opts: dict[str, Any],
) -> None:
    """The sample file's content, written at `path`."""
    inst = INSTANCES[instance]
    with h5py.File(path, "w") as f:
        f.attrs["synthetic"] = True
        f.attrs["description"] = f"{DESCRIPTION} {instance} scooping sample (not real data)"
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args(instance, cameras, size, ground_truth))
        names = []
        total = 0
        for i in range(demos):
            steps = list(scene.scoop_episode(instance, frames, seed * 1000 + i, size, cameras))
            names.append(f"demo_{i + 1}")
            demo = data.create_group(names[-1])
            demo.attrs["num_samples"] = len(steps)
            demo.attrs["ep_meta"] = json.dumps({"lang": inst.instruction, "instance": instance})
            _write_demo(demo, steps, _observations(steps, cameras, ground_truth), opts)
            total += len(steps)
        data.attrs["total"] = total
        n_valid = max(1, demos // 5) if demos > 1 else 0
        f.create_dataset("mask/train", data=np.array(names[: demos - n_valid], dtype="S"))
        f.create_dataset("mask/valid", data=np.array(names[demos - n_valid :], dtype="S"))


def _write_demo(
    demo: h5py.Group, steps: list[scene.Step], obs: dict[str, np.ndarray], opts: dict[str, Any]
) -> None:
    """One demo's arrays as robomimic lays them out: obs/<key>, actions, rewards, dones."""
    n = len(steps)
    for key, value in obs.items():
        chunks = (1, *value.shape[1:]) if opts and value.ndim > 2 else None
        demo.create_dataset(f"obs/{key}", data=value, chunks=chunks, **opts)
    demo.create_dataset("actions", data=np.stack([s.action for s in steps]).astype(np.float64))
    demo.create_dataset("rewards", data=np.zeros(n))
    demo.create_dataset("dones", data=np.r_[np.zeros(n - 1), 1].astype(np.int64))


def env_args(
    instance: str, cameras: Sequence[str], size: int, ground_truth: bool
) -> dict[str, Any]:
    """robosuite-style `env_args`: the cameras rendered and, with ground truth, the names of
    the segmentation classes (id -> name, JSON keys are strings)."""
    kwargs: dict[str, Any] = {
        "instance": instance,
        "camera_names": list(cameras),
        "camera_heights": size,
        "camera_widths": size,
        "camera_depths": ground_truth,
        "camera_segmentations": "class" if ground_truth else None,
    }
    if ground_truth:
        names = scene.class_names(instance)
        kwargs[schema.SEGMENTATION_CLASSES] = {"class": {str(k): v for k, v in names.items()}}
        kwargs["camera_depth_units"] = "m"
    return {"env_name": "ScoopBowlToBowl", "type": 1, "env_kwargs": kwargs}


def _observations(
    steps: list[scene.Step], cameras: Sequence[str], ground_truth: bool
) -> dict[str, np.ndarray]:
    obs: dict[str, np.ndarray] = {}
    for cam in cameras:
        obs[f"{cam}_image"] = np.stack([s.frame.images[cam] for s in steps])
        if ground_truth:
            depth = np.stack([s.frame.depth[cam] for s in steps])
            seg = np.stack([s.frame.segmentation[cam] for s in steps])
            obs[schema.depth_key(cam)] = depth[..., None]
            obs[schema.segmentation_key(cam, "class")] = seg[..., None].astype(np.int32)
    obs["robot0_eef_pos"] = np.stack([s.eef_pos for s in steps]).astype(np.float64)
    obs["robot0_eef_quat"] = np.stack([s.eef_quat for s in steps]).astype(np.float64)
    obs["robot0_gripper_qpos"] = np.stack([s.gripper_qpos for s in steps]).astype(np.float64)
    return obs


def is_sample_hdf5(path: Path) -> bool:
    """A file this writer wrote (what `--force` may replace): its attributes say so."""
    try:
        with h5py.File(path, "r") as f:
            text = f.attrs.get("description", "")
            return bool(f.attrs.get("synthetic")) and str(text).startswith(DESCRIPTION)
    except Exception:  # not HDF5, unreadable, damaged: not ours to replace
        return False
