"""Run with .venv's Python and .venv-robomimic on PYTHONPATH (robomimic 0.3.0): read a robomimic
export through robomimic's own `SequenceDataset`, and save what it returns.

The observation keys get robomimic's modalities as a training config would name them (RGB
frames `rgb`, each camera's mask and depth `depth`, the rest `low_dim`); every demo is read
whole (`get_trajectory_at_index`), one training sample is taken (`__getitem__`, a 4-step
sequence) and its depth observations processed as the policy's encoder gets them
(`ObsUtils.process_obs`). Each filter key is opened as `filter_by_attribute`. Written to an
.npz (no pickle), per key every demo concatenated in robomimic's demo order, with a JSON line
on stdout: the demos, their lengths, the filter keys' demos, the processed shapes.

Usage: python robomimic_sequence_dataset.py EXPORT.hdf5 OUT.npz KEY:MODALITY...
"""

import json
import sys

import h5py
import numpy as np
import robomimic
import robomimic.utils.obs_utils as ObsUtils
from robomimic.utils.dataset import SequenceDataset

DATASET_KEYS = ["actions", "rewards", "dones"]  # robomimic's default train.dataset_keys


def main(path: str, out: str, specs: list[str]) -> None:
    modalities: dict[str, list[str]] = {}
    for spec in specs:
        key, modality = spec.rsplit(":", 1)
        modalities.setdefault(modality, []).append(key)
    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": modalities})
    keys = [k for ks in modalities.values() for k in ks]
    ds = SequenceDataset(
        hdf5_path=path,
        obs_keys=keys,
        dataset_keys=DATASET_KEYS,
        load_next_obs=False,
        seq_length=4,
        hdf5_cache_mode=None,
    )
    parts: dict[str, list[np.ndarray]] = {k: [] for k in [*keys, "actions"]}
    lengths = []
    for i in range(len(ds.demos)):
        traj = ds.get_trajectory_at_index(i)
        for k in keys:
            parts[k].append(traj["obs"][k])
        parts["actions"].append(traj["actions"])
        lengths.append(len(traj["actions"]))
    sample = ds[0]
    processed = {
        k: list(ObsUtils.process_obs(sample["obs"][k], obs_key=k).shape)
        for k in modalities.get("depth", [])
    }
    with h5py.File(path, "r") as f:
        filters = list(f["mask"].keys()) if "mask" in f else []
    filtered = {}
    for key in filters:
        sub = SequenceDataset(
            hdf5_path=path,
            obs_keys=keys,
            dataset_keys=["actions"],
            load_next_obs=False,
            filter_by_attribute=key,
        )
        filtered[key] = list(sub.demos)
    np.savez(out, **{k: np.concatenate(v) for k, v in parts.items()})
    print(
        json.dumps(
            {
                "robomimic": robomimic.__version__,
                "demos": list(ds.demos),
                "lengths": lengths,
                "samples": len(ds),
                "filters": filtered,
                "sample_actions": list(sample["actions"].shape),
                "sample_rewards": sample["rewards"].tolist(),
                "sample_dones": sample["dones"].tolist(),
                "processed": processed,
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
