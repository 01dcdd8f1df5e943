"""Isaac Lab (Mimic) HDF5 files: robomimic's layout with groups under obs/.

The file is written as Isaac Lab writes it (`isaaclab.utils.datasets.HDF5DatasetFileHandler`:
`data.attrs["total"]`, `env_args` of type 2, demos from `demo_0` with `num_samples`, `seed`
and `success` attributes, every dataset gzip-compressed, `initial_state/` and `states/` groups
beside `obs/`) with the observations its Mimic recorders add: the policy's own obs keys,
`actions` among them (the last action), and `obs/datagen_info/` with `(T, 4, 4)` float32 poses
and `(T,)` bool subtask signals, one group level deeper per end effector and object.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.store import Store

DEMOS = {"demo_0": 6, "demo_2": 9}  # demo_1 failed and was removed: `total` is stale
PLAIN = {  # obs key -> (row shape, dtype), as Isaac Lab's stack-cube Mimic task records them
    "actions": ((7,), np.float32),
    "joint_pos": ((9,), np.float32),
    "joint_vel": ((9,), np.float32),
    "object": ((39,), np.float32),
    "cube_positions": ((9,), np.float32),
    "cube_orientations": ((12,), np.float32),
    "eef_pos": ((3,), np.float32),
    "eef_quat": ((4,), np.float32),
    "gripper_pos": ((2,), np.float32),
    "table_cam": ((12, 16, 3), np.uint8),
    "wrist_cam": ((12, 16, 3), np.uint8),
}
POSES = {
    "object_pose": ["cube_1", "cube_2", "cube_3"],
    "eef_pose": ["franka"],
    "target_eef_pose": ["franka"],
}
SIGNALS = ["grasp_1", "stack_1", "grasp_2"]
# Frames compared exactly are stored with zstd: libjxl's lossless effort 1 (the jpegxl default)
# has been seen to change a pixel of one in a few hundred small noise frames (this file's
# demo_2 wrist_cam frame 8 among them), which is the codec's concern, not this test's.
EXACT = ("--images", "zstd")
STATE = {
    "articulation/robot": {
        "joint_position": 9,
        "joint_velocity": 9,
        "root_pose": 7,
        "root_velocity": 6,
    },
    "rigid_object/cube_1": {"root_pose": 7, "root_velocity": 6},
}


def write_isaaclab_mimic(path: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    gz = {"compression": "gzip"}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = 0
        data.attrs["env_args"] = json.dumps(
            {"env_name": "Isaac-Stack-Cube-Franka-IK-Rel-Mimic-v0", "type": 2}
        )
        for name, n in {"demo_0": 6, "demo_1": 4, "demo_2": 9}.items():
            demo = data.create_group(name)
            demo.attrs["num_samples"] = n
            demo.attrs["seed"] = 42
            demo.attrs["success"] = True
            demo.create_dataset("actions", data=rng.normal(size=(n, 7)).astype(np.float32), **gz)
            obs = demo.create_group("obs")
            for key, (row, dtype) in PLAIN.items():
                if dtype == np.uint8:
                    value = rng.integers(0, 256, (n, *row), dtype=np.uint8)
                else:
                    value = rng.normal(size=(n, *row)).astype(dtype)
                obs.create_dataset(key, data=value, **gz)
            info = obs.create_group("datagen_info")
            for kind, names in POSES.items():
                for pose in names:
                    value = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
                    value[:, :3, 3] = rng.normal(size=(n, 3))
                    info.create_dataset(f"{kind}/{pose}", data=value, **gz)
            for k, signal in enumerate(SIGNALS):
                info.create_dataset(
                    f"subtask_term_signals/{signal}", data=np.arange(n) >= k + 2, **gz
                )
            for prefix, fields in STATE.items():
                for field, width in fields.items():
                    for group, rows in (("initial_state", 1), ("states", n)):
                        value = rng.normal(size=(rows, width)).astype(np.float32)
                        demo.create_dataset(f"{group}/{prefix}/{field}", data=value, **gz)
            data.attrs["total"] += n
        del data["demo_1"]  # as a failed demo is removed afterwards: `total` stays 19
    return path


def _source(path: Path, key: str) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return np.concatenate([f[f"data/{d}/{key}"][()] for d in DEMOS])


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    """The warnings a run logged (`s2` prints each as one `WARNING: ...` line on stderr)."""
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_isaaclab_mimic_file_imports_its_plain_obs_keys(
    tmp_path: Path, run_cli, caplog: pytest.LogCaptureFixture
) -> None:
    src = write_isaaclab_mimic(tmp_path / "mimic.hdf5")
    out = tmp_path / "mimic.zarr"
    rc, _, err = run_cli("import", "hdf5", src, out, *EXACT)
    assert rc == 0, err
    warnings = _warnings(caplog)
    assert len(warnings) == 2, warnings
    assert warnings[0] == (
        f"{src}: demo_0/obs: groups not imported: datagen_info (8 datasets inside); "
        "to import one, name its path with --lowdim: datagen_info/eef_pose/franka is stored as "
        "datagen_info.eef_pose.franka"
    )
    assert warnings[1] == (f"{src}: data.attrs['total'] is 19 but the demos hold 15 steps; ignored")
    store = Store(out)
    assert store.data_keys() == sorted([*PLAIN, "action"])
    assert store.cameras() == ["table_cam", "wrist_cam"]
    assert store.episode_names == list(DEMOS)
    assert store.episode_ends.tolist() == [6, 15]
    for key, (_, dtype) in PLAIN.items():
        got = store.read(key)
        assert got.dtype == dtype
        np.testing.assert_array_equal(got, _source(src, f"obs/{key}"))
    # Isaac Lab's obs/actions (the policy's last action) is an observation of its own name,
    # beside data/action, the demo's actions
    np.testing.assert_array_equal(store.read("action"), _source(src, "actions"))
    assert not np.array_equal(store.read("actions"), store.read("action"))
    report = store.attrs["import_report"]
    assert report["warnings"] == [w.removeprefix(f"{src}: ") for w in warnings]
    assert store.attrs["source"]["env_args"]["type"] == 2


def test_lowdim_naming_plain_keys_ignores_the_groups(
    tmp_path: Path, run_cli, caplog: pytest.LogCaptureFixture
) -> None:
    src = write_isaaclab_mimic(tmp_path / "mimic.hdf5")
    out = tmp_path / "plain.zarr"
    rc, _, err = run_cli(
        "import", "hdf5", src, out, "--lowdim", "eef_pos", "--lowdim", "gripper_pos", *EXACT
    )
    assert rc == 0, err
    assert not any("groups" in w for w in _warnings(caplog))
    store = Store(out)
    assert store.data_keys() == ["action", "eef_pos", "gripper_pos", "table_cam", "wrist_cam"]
    for key in ("eef_pos", "gripper_pos", "table_cam"):
        np.testing.assert_array_equal(store.read(key), _source(src, f"obs/{key}"))


def test_a_dataset_inside_obs_groups_imports_under_its_flattened_name(
    tmp_path: Path, run_cli
) -> None:
    src = write_isaaclab_mimic(tmp_path / "mimic.hdf5")
    out = tmp_path / "nested.zarr"
    asked = ["eef_pos", "datagen_info/eef_pose/franka", "datagen_info/subtask_term_signals/grasp_1"]
    rc, _, err = run_cli("import", "hdf5", src, out, *(a for k in asked for a in ("--lowdim", k)))
    assert rc == 0, err
    store = Store(out)
    pose, signal = "datagen_info.eef_pose.franka", "datagen_info.subtask_term_signals.grasp_1"
    assert store.data_keys() == sorted(["action", "eef_pos", pose, signal, *store.cameras()])
    got = store.read(pose)
    assert got.dtype == np.float32 and got.shape == (15, 4, 4)
    np.testing.assert_array_equal(got, _source(src, "obs/datagen_info/eef_pose/franka"))
    got = store.read(signal)
    assert got.dtype == np.bool_
    np.testing.assert_array_equal(
        got, _source(src, "obs/datagen_info/subtask_term_signals/grasp_1")
    )
    assert store.attrs["lowdim"] == ["eef_pos", signal] and store.attrs["maps"] == [pose]
    assert store.attrs["import_report"]["obs_paths"] == {
        pose: "datagen_info/eef_pose/franka",
        signal: "datagen_info/subtask_term_signals/grasp_1",
    }


@pytest.mark.parametrize(
    ("asked", "message"),
    [
        (
            "datagen_info",
            "obs/datagen_info in demo_0 is a group; name a dataset inside it, e.g. "
            "datagen_info/eef_pose/franka",
        ),
        (
            "datagen_info/eef_pose/panda",
            "low-dim key 'datagen_info/eef_pose/panda' is not in obs; keys that exist: actions, "
            "cube_orientations, cube_positions, eef_pos, eef_quat, gripper_pos, joint_pos, "
            "joint_vel, object, table_cam, wrist_cam, datagen_info/eef_pose/franka, "
            "datagen_info/object_pose/cube_1,",
        ),
        (
            "datagen_info/eef_pose",
            "/data/demo_0/obs/datagen_info/eef_pose is a group; expected the low-dim "
            "observation dataset",
        ),
        ("datagen_info//eef_pose/franka", "low-dim key 'datagen_info//eef_pose/franka' is not"),
        ("datagen_info/./eef_pose/franka", "low-dim key 'datagen_info/./eef_pose/franka' is not"),
    ],
)
def test_what_cannot_be_imported_from_obs_groups_is_named(
    tmp_path: Path, run_cli, asked: str, message: str
) -> None:
    src = write_isaaclab_mimic(tmp_path / "mimic.hdf5")
    out = tmp_path / "bad.zarr"
    rc, _, err = run_cli("import", "hdf5", src, out, "--lowdim", asked)
    assert rc == 2 and err.strip().splitlines()[-1].startswith(f"s2: error: {src}: {message}")
    assert not out.exists()


def test_two_keys_of_one_array_name_and_a_group_that_is_a_dataset_elsewhere(
    tmp_path: Path, run_cli
) -> None:
    src = write_isaaclab_mimic(tmp_path / "mimic.hdf5")
    with h5py.File(src, "r+") as f:
        for demo, n in DEMOS.items():
            f[f"data/{demo}/obs"].create_dataset("datagen_info.eef_pose.franka", data=np.zeros(n))
    rc, _, err = run_cli(
        "import", "hdf5", src, tmp_path / "a.zarr",
        "--lowdim", "datagen_info.eef_pose.franka", "--lowdim", "datagen_info/eef_pose/franka",
    )  # fmt: skip
    assert (
        rc == 2
        and (
            "obs/datagen_info.eef_pose.franka and obs/datagen_info/eef_pose/franka would both be "
            "stored as data/datagen_info.eef_pose.franka; leave one out with --lowdim"
        )
        in err
    )
    with h5py.File(src, "r+") as f:
        del f["data/demo_2/obs/datagen_info"]
        f["data/demo_2/obs"].create_dataset("datagen_info", data=np.zeros(9))
    rc, _, err = run_cli("import", "hdf5", src, tmp_path / "b.zarr")
    assert (
        rc == 2
        and (
            "demo_2: obs/datagen_info is a dataset, but a group in demo_0; export the file again "
            "with one layout for every demo"
        )
        in err
    )
    assert not (tmp_path / "a.zarr").exists() and not (tmp_path / "b.zarr").exists()
