"""The synthetic HDF5 sample: the scooping scene written in RoboCasa's robomimic layout.

Kept apart from the importer (`pipeline.sources.hdf5`) so that editing the synthetic scene does
not invalidate the import of every real source (DVC tracks `pipeline/sources` as the importers'
code). One of two h5py users, with the importer.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from pipeline.errors import SourceError
from pipeline.outputs import claim_output
from pipeline.samples import scene

DESCRIPTION = "s2-pipeline synthetic"


def write_sample_hdf5(
    out: str | Path,
    *,
    instance: str = "rice",
    demos: int = 6,
    seed: int = 0,
    frames: int | None = None,
    compress: bool = False,
    force: bool = False,
) -> Path:
    """Write a synthetic RoboCasa-layout file of bowl-to-bowl scooping (see pipeline.samples.scene).

    Layout as RoboCasa's: three 128x128 cameras under obs/, eef pose and gripper low-dim keys,
    12-D actions, `ep_meta` JSON with `lang` per demo, `env_args`, and train/valid filter keys.
    Written to a temporary sibling and renamed, so an interrupted run leaves nothing behind.
    """
    out = Path(out)
    if demos < 1:
        raise SourceError(f"{out}: --demos must be at least 1")
    out.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    opts: dict[str, Any] = {"compression": "gzip", "compression_opts": 4} if compress else {}
    with claim_output(out, force=force, owned=is_sample_hdf5, what="sample file") as claim:
        with h5py.File(claim.tmp, "w") as f:
            f.attrs["synthetic"] = True
            f.attrs["description"] = f"{DESCRIPTION} {instance} scooping sample (not real data)"
            data = f.create_group("data")
            env_args = {
                "env_name": "ScoopBowlToBowl",
                "type": 1,
                "env_kwargs": {"instance": instance},
            }
            data.attrs["env_args"] = json.dumps(env_args)
            names = []
            total = 0
            for i in range(demos):
                n = int(frames) if frames else int(rng.integers(40, 61))
                steps = list(scene.scoop_episode(instance, n, seed=seed * 1000 + i))
                name = f"demo_{i + 1}"
                names.append(name)
                demo = data.create_group(name)
                demo.attrs["num_samples"] = n
                demo.attrs["ep_meta"] = json.dumps(
                    {"lang": scene.INSTRUCTIONS[instance], "instance": instance}
                )
                for cam in scene.CAMERAS:
                    img = np.stack([s.images[cam] for s in steps])
                    demo.create_dataset(
                        f"obs/{cam}_image",
                        data=img,
                        chunks=(1, *img.shape[1:]) if compress else None,
                        **opts,
                    )
                demo.create_dataset(
                    "obs/robot0_eef_pos",
                    data=np.stack([s.eef_pos for s in steps]).astype(np.float64),
                )
                demo.create_dataset(
                    "obs/robot0_eef_quat",
                    data=np.stack([s.eef_quat for s in steps]).astype(np.float64),
                )
                demo.create_dataset(
                    "obs/robot0_gripper_qpos",
                    data=np.stack([s.gripper_qpos for s in steps]).astype(np.float64),
                )
                demo.create_dataset(
                    "actions", data=np.stack([s.action for s in steps]).astype(np.float64)
                )
                demo.create_dataset("rewards", data=np.zeros(n))
                demo.create_dataset("dones", data=np.r_[np.zeros(n - 1), 1].astype(np.int64))
                total += n
            data.attrs["total"] = total
            n_valid = max(1, demos // 5) if demos > 1 else 0
            f.create_dataset("mask/train", data=np.array(names[: demos - n_valid], dtype="S"))
            f.create_dataset("mask/valid", data=np.array(names[demos - n_valid :], dtype="S"))
        claim.commit()
    return out


def is_sample_hdf5(path: Path) -> bool:
    """A file this writer wrote (what `--force` may replace): its attributes say so."""
    try:
        with h5py.File(path, "r") as f:
            text = f.attrs.get("description", "")
            return bool(f.attrs.get("synthetic")) and str(text).startswith(DESCRIPTION)
    except Exception:  # not HDF5, unreadable, damaged: not ours to replace
        return False
