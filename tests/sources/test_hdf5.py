"""HDF5 import: exact values, ordering, metadata, filter keys, selections, the sample file."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline import schema
from pipeline.errors import SourceError, StoreError
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources import digest
from pipeline.sources.hdf5 import demo_order, import_hdf5
from pipeline.store import Store
from tests.conftest import hdf5_source, random_demo, write_robomimic


def test_demo_order_is_numeric() -> None:
    assert demo_order(["demo_10", "demo_2", "demo_1", "mask", "demo_x"]) == [
        "demo_1",
        "demo_2",
        "demo_10",
    ]


def test_sample_imports_exactly(sample_h5: Path, tmp_path: Path) -> None:
    out = tmp_path / "rice.zarr"
    report = import_hdf5(hdf5_source(sample_h5), out)
    store = Store(out, kind="imported")
    assert (report.episodes, report.frames) == (3, 36)
    with h5py.File(sample_h5, "r") as f:
        demos = ["demo_1", "demo_2", "demo_3"]
        assert store.episode_names == demos
        np.testing.assert_array_equal(store.episode_ends, [12, 24, 36])
        for key in f["data/demo_1/obs"]:
            want = np.concatenate([f[f"data/{d}/obs/{key}"][()] for d in demos])
            got = store.array(key)[:]
            if key.endswith("_image"):
                assert got.dtype == np.uint8
                np.testing.assert_array_equal(got, want)
            elif key.endswith("_segmentation_class"):  # ground-truth class ids stay integers
                assert got.dtype == np.int32 and got.shape == (36, 128, 128, 1)
                np.testing.assert_array_equal(got, want)
            else:
                assert got.dtype == np.float32
                np.testing.assert_array_equal(got, want.astype(np.float32))
        actions = np.concatenate([f[f"data/{d}/actions"][()] for d in demos])
        np.testing.assert_array_equal(store.array("action")[:], actions.astype(np.float32))
        assert store.array("action").shape == (36, 12)
        env_args = json.loads(f["data"].attrs["env_args"])
    assert (
        store.meta_strings(schema.EPISODE_INSTRUCTION) == ["scoop the rice into the empty bowl"] * 3
    )
    assert store.filter_keys() == {"train": [0, 1], "valid": [2]}
    assert store.attrs["source"]["env_args"] == env_args
    assert store.attrs["source"]["synthetic"] is True
    assert len(store.attrs["source"]["sha256"]) == 64
    assert store.attrs["schema"] == "imported" and store.attrs["schema_version"] == 1
    img = store.array("robot0_eye_in_hand_image")
    rows = store.attrs["storage"]["data/robot0_eye_in_hand_image"]["chunk_rows"]  # auto's choice
    assert img.chunks == (rows, 128, 128, 3) and img.shards is not None


def test_source_sha256_is_the_files_and_cached(
    sample_h5: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import_hdf5(hdf5_source(sample_h5), tmp_path / "a.zarr")
    want = hashlib.sha256(sample_h5.read_bytes()).hexdigest()  # what `sha256sum` prints
    assert Store(tmp_path / "a.zarr").attrs["source"]["sha256"] == want

    def no_child(*args: object, **kwargs: object) -> None:
        raise AssertionError("hashed again")

    monkeypatch.setattr(digest.subprocess, "Popen", no_child)
    import_hdf5(hdf5_source(sample_h5, lowdim=[]), tmp_path / "b.zarr")
    assert Store(tmp_path / "b.zarr").attrs["source"]["sha256"] == want


def test_numbering_gaps_and_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    demos = {
        name: random_demo(rng, n, lang=f"task {name}")
        for name, n in [("demo_10", 3), ("demo_2", 5), ("demo_0", 2), ("demo_7", 4)]
    }
    src = write_robomimic(
        tmp_path / "gaps.hdf5",
        demos,
        masks={"train": ["demo_10", "demo_0"], "valid": ["demo_7", "demo_2"]},
    )
    store = Store(import_hdf5(hdf5_source(src), tmp_path / "out.zarr") and tmp_path / "out.zarr")
    order = ["demo_0", "demo_2", "demo_7", "demo_10"]
    assert store.episode_names == order
    np.testing.assert_array_equal(store.episode_ends, np.cumsum([2, 5, 4, 3]))
    want = np.concatenate([demos[d]["obs"]["agentview_image"] for d in order])
    np.testing.assert_array_equal(store.array("agentview_image")[:], want)
    np.testing.assert_array_equal(
        store.array("object")[:], np.concatenate([demos[d]["obs"]["object"] for d in order])
    )
    assert store.meta_strings(schema.EPISODE_INSTRUCTION) == [f"task {d}" for d in order]
    assert store.filter_keys() == {"train": [0, 3], "valid": [1, 2]}


def test_filter_key_imports_one_subset(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    demos = {f"demo_{i}": random_demo(rng, i + 1) for i in range(1, 6)}
    src = write_robomimic(
        tmp_path / "f.hdf5",
        demos,
        masks={"valid": ["demo_4", "demo_2"], "train": ["demo_1", "demo_3"]},
    )
    out = tmp_path / "valid.zarr"
    import_hdf5(hdf5_source(src, filter_key="valid"), out)
    store = Store(out)
    assert store.episode_names == ["demo_2", "demo_4"]
    np.testing.assert_array_equal(store.episode_ends, [3, 8])
    assert store.filter_keys() == {"train": [], "valid": [0, 1]}
    with pytest.raises(SourceError, match=r"no filter key 'test'.*train, valid|valid, train"):
        import_hdf5(hdf5_source(src, filter_key="test"), tmp_path / "x.zarr")


def test_camera_and_lowdim_selection(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    demos = {"demo_1": random_demo(rng, 4, cams=("frontview_image", "wrist_image"))}
    src = write_robomimic(tmp_path / "c.hdf5", demos)
    out = tmp_path / "c.zarr"
    import_hdf5(hdf5_source(src, cameras=["wrist_image"], lowdim=["object"]), out)
    store = Store(out)
    assert store.data_keys() == ["action", "object", "wrist_image"]
    np.testing.assert_array_equal(
        store.array("wrist_image")[:], demos["demo_1"]["obs"]["wrist_image"]
    )
    with pytest.raises(
        SourceError,
        match="camera key 'left_image' is not in obs; keys that exist: "
        "frontview_image, object, robot0_eef_pos, wrist_image",
    ):
        import_hdf5(hdf5_source(src, cameras=["left_image"]), tmp_path / "d.zarr")
    with pytest.raises(SourceError, match="low-dim key 'joint_pos'"):
        import_hdf5(hdf5_source(src, lowdim=["joint_pos"]), tmp_path / "d.zarr")
    assert not (tmp_path / "d.zarr").exists()


def test_key_as_camera_and_lowdim_refused_or_not_duplicated(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    demos = {"demo_1": random_demo(rng, 4)}
    demos["demo_1"]["obs"]["wrist_rgb"] = rng.integers(0, 256, (4, 8, 8, 3), dtype=np.uint8)
    src = write_robomimic(tmp_path / "k.hdf5", demos)
    # A camera named with --camera leaves the default low-dim keys.
    import_hdf5(hdf5_source(src, cameras=["wrist_rgb"]), tmp_path / "a.zarr")
    store = Store(tmp_path / "a.zarr")
    assert store.data_keys() == ["action", "object", "robot0_eef_pos", "wrist_rgb"]
    assert store.array("wrist_rgb").dtype == np.uint8
    with pytest.raises(SourceError, match="'agentview_image' is given both as a camera and"):
        import_hdf5(hdf5_source(src, lowdim=["agentview_image"]), tmp_path / "b.zarr")
    assert not (tmp_path / "b.zarr").exists()


def test_gzip_obs_and_many_shards(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(schema, "SHARD_BYTES", 8 * 8 * 3 * 5)  # 5 frames a shard
    monkeypatch.setattr(schema, "WINDOW_FRAMES", 1)  # 1 frame a chunk
    rng = np.random.default_rng(3)
    demos = {f"demo_{i}": random_demo(rng, 7 + i) for i in range(1, 4)}
    src = write_robomimic(tmp_path / "gz.hdf5", demos, compression="gzip")
    out = tmp_path / "gz.zarr"
    import_hdf5(hdf5_source(src, storage={"images": "jpegxl"}), out)  # a frame a chunk
    store = Store(out)
    img = store.array("agentview_image")
    assert img.shards == (5, 8, 8, 3)
    want = np.concatenate([d["obs"]["agentview_image"] for d in demos.values()])
    np.testing.assert_array_equal(img[:], want)
    np.testing.assert_array_equal(img[13:17], want[13:17])
    assert len(list((out / "data" / "agentview_image" / "c").iterdir())) == 6  # ceil(27 / 5)


def test_output_exists_needs_force(sample_h5: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.zarr"
    import_hdf5(hdf5_source(sample_h5), out)
    with pytest.raises(StoreError, match="already exists; pass --force"):
        import_hdf5(hdf5_source(sample_h5), out)
    import_hdf5(hdf5_source(sample_h5, filter_key="valid"), out, force=True)
    assert Store(out).episode_names == ["demo_3"]


def test_sample_is_deterministic_and_instances_differ(tmp_path: Path) -> None:
    a = write_sample_hdf5(tmp_path / "a.hdf5", instance="rice", demos=2, seed=5, frames=10)
    b = write_sample_hdf5(tmp_path / "b.hdf5", instance="rice", demos=2, seed=5, frames=10)
    c = write_sample_hdf5(tmp_path / "c.hdf5", instance="cereal", demos=2, seed=5, frames=10)
    with h5py.File(a) as fa, h5py.File(b) as fb, h5py.File(c) as fc:
        key = "data/demo_1/obs/robot0_eye_in_hand_image"
        np.testing.assert_array_equal(fa[key][()], fb[key][()])
        # Same motion, different granules: actions equal, pictures differ.
        np.testing.assert_array_equal(fa["data/demo_1/actions"][()], fc["data/demo_1/actions"][()])
        assert (fa[key][()] != fc[key][()]).any()
        assert fa.attrs["synthetic"]
        assert json.loads(fa["data/demo_1"].attrs["ep_meta"])["lang"].startswith("scoop the rice")
        assert fa["data/demo_1/actions"].shape == (10, 12)
        # Each camera with the ground truth robosuite renders on request (the scene's own).
        assert sorted(fa["data/demo_1/obs"]) == [
            *(f"robot0_agentview_left_{k}" for k in ("depth", "image", "segmentation_class")),
            *(f"robot0_agentview_right_{k}" for k in ("depth", "image", "segmentation_class")),
            "robot0_eef_pos",
            "robot0_eef_quat",
            *(f"robot0_eye_in_hand_{k}" for k in ("depth", "image", "segmentation_class")),
            "robot0_gripper_qpos",
        ]
        seg = fa["data/demo_1/obs/robot0_eye_in_hand_segmentation_class"]
        assert seg.dtype == np.int32 and seg.shape == (10, 128, 128, 1)
        assert fa["data/demo_1/obs/robot0_eye_in_hand_depth"].dtype == np.float32
        classes = json.loads(fa["data"].attrs["env_args"])["env_kwargs"]["segmentation_classes"]
        assert classes == {"class": {"0": "table", "1": "rice", "2": "bowl", "3": "spoon"}}


def test_unknown_filter_names_are_counted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(6)
    src = write_robomimic(
        tmp_path / "f.hdf5",
        {"demo_1": random_demo(rng, 3), "demo_2": random_demo(rng, 2)},
        masks={"train": ["demo_1", "demo_7", "demo_9"], "valid": ["demo_2"]},
    )
    report = import_hdf5(hdf5_source(src), tmp_path / "o.zarr")
    assert report.filters["train"] == {
        "kept": 1,
        "unknown": ["demo_7", "demo_9"],
        "not_imported": 0,
    }
    assert "mask/train: 2 names are not demos in data ('demo_7' and 1 more)" in caplog.text
    store = Store(tmp_path / "o.zarr")
    assert store.filter_keys() == {"train": [0], "valid": [1]}
    assert store.attrs["import_report"]["filters"]["train"]["unknown"] == ["demo_7", "demo_9"]
    subset = import_hdf5(hdf5_source(src, filter_key="valid"), tmp_path / "v.zarr")
    assert subset.filters["train"]["not_imported"] == 1


def test_nonfinite_policy_keep_counts(tmp_path: Path, run_cli) -> None:
    rng = np.random.default_rng(7)
    demo = random_demo(rng, 4)
    demo["actions"][1, 2] = np.nan
    demo["obs"]["robot0_eef_pos"][0, :] = np.inf
    src = write_robomimic(tmp_path / "n.hdf5", {"demo_1": demo})
    rc, _, err = run_cli("import", "hdf5", src, tmp_path / "o.zarr")
    assert rc == 2 and "pass --on-nonfinite keep" in err and not (tmp_path / "o.zarr").exists()
    rc, _, _ = run_cli("import", "hdf5", src, tmp_path / "o.zarr", "--on-nonfinite", "keep")
    assert rc == 0
    report = Store(tmp_path / "o.zarr").attrs["import_report"]
    assert report["nonfinite"] == {"actions": 1, "obs/robot0_eef_pos": 3}
    assert Store(tmp_path / "o.zarr").attrs["params"]["on_nonfinite"] == "keep"
