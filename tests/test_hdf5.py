"""HDF5 import: exact values, ordering, metadata, filter keys, and every bad input we know of."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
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
from tests.conftest import REALDATA, needs_realdata, random_demo, write_robomimic


def test_demo_order_is_numeric() -> None:
    assert demo_order(["demo_10", "demo_2", "demo_1", "mask", "demo_x"]) == [
        "demo_1",
        "demo_2",
        "demo_10",
    ]


def test_sample_imports_exactly(sample_h5: Path, tmp_path: Path) -> None:
    out = tmp_path / "rice.zarr"
    report = import_hdf5(sample_h5, out)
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
    assert img.chunks == (1, 128, 128, 3) and img.shards is not None  # JPEG-XL: a frame a chunk


def test_source_sha256_is_the_files_and_cached(
    sample_h5: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import_hdf5(sample_h5, tmp_path / "a.zarr")
    want = hashlib.sha256(sample_h5.read_bytes()).hexdigest()  # what `sha256sum` prints
    assert Store(tmp_path / "a.zarr").attrs["source"]["sha256"] == want

    def no_child(*args: object, **kwargs: object) -> None:
        raise AssertionError("hashed again")

    monkeypatch.setattr(digest.subprocess, "Popen", no_child)
    import_hdf5(sample_h5, tmp_path / "b.zarr", lowdim=[])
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
    store = Store(import_hdf5(src, tmp_path / "out.zarr") and tmp_path / "out.zarr")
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
    import_hdf5(src, out, filter_key="valid")
    store = Store(out)
    assert store.episode_names == ["demo_2", "demo_4"]
    np.testing.assert_array_equal(store.episode_ends, [3, 8])
    assert store.filter_keys() == {"train": [], "valid": [0, 1]}
    with pytest.raises(SourceError, match=r"no filter key 'test'.*train, valid|valid, train"):
        import_hdf5(src, tmp_path / "x.zarr", filter_key="test")


def test_camera_and_lowdim_selection(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    demos = {"demo_1": random_demo(rng, 4, cams=("frontview_image", "wrist_image"))}
    src = write_robomimic(tmp_path / "c.hdf5", demos)
    out = tmp_path / "c.zarr"
    import_hdf5(src, out, cameras=["wrist_image"], lowdim=["object"])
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
        import_hdf5(src, tmp_path / "d.zarr", cameras=["left_image"])
    with pytest.raises(SourceError, match="low-dim key 'joint_pos'"):
        import_hdf5(src, tmp_path / "d.zarr", lowdim=["joint_pos"])
    assert not (tmp_path / "d.zarr").exists()


def test_key_as_camera_and_lowdim_refused_or_not_duplicated(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    demos = {"demo_1": random_demo(rng, 4)}
    demos["demo_1"]["obs"]["wrist_rgb"] = rng.integers(0, 256, (4, 8, 8, 3), dtype=np.uint8)
    src = write_robomimic(tmp_path / "k.hdf5", demos)
    # A camera named with --camera leaves the default low-dim keys.
    import_hdf5(src, tmp_path / "a.zarr", cameras=["wrist_rgb"])
    store = Store(tmp_path / "a.zarr")
    assert store.data_keys() == ["action", "object", "robot0_eef_pos", "wrist_rgb"]
    assert store.array("wrist_rgb").dtype == np.uint8
    with pytest.raises(SourceError, match="'agentview_image' is given both as a camera and"):
        import_hdf5(src, tmp_path / "b.zarr", lowdim=["agentview_image"])
    assert not (tmp_path / "b.zarr").exists()


def test_camera_dtype_checked_in_every_demo(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    other = random_demo(rng, 3)
    other["obs"]["agentview_image"] = other["obs"]["agentview_image"].astype(np.float32) / 255
    src = write_robomimic(tmp_path / "f.hdf5", {"demo_1": random_demo(rng, 3), "demo_2": other})
    _expect(src, tmp_path, "demo_2: camera agentview_image is float32; expected uint8")


def test_gzip_obs_and_many_shards(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(schema, "SHARD_BYTES", 8 * 8 * 3 * 5)  # 5 frames a shard
    monkeypatch.setattr(schema, "WINDOW_FRAMES", 1)  # 1 frame a chunk
    rng = np.random.default_rng(3)
    demos = {f"demo_{i}": random_demo(rng, 7 + i) for i in range(1, 4)}
    src = write_robomimic(tmp_path / "gz.hdf5", demos, compression="gzip")
    out = tmp_path / "gz.zarr"
    import_hdf5(src, out)
    store = Store(out)
    img = store.array("agentview_image")
    assert img.shards == (5, 8, 8, 3)
    want = np.concatenate([d["obs"]["agentview_image"] for d in demos.values()])
    np.testing.assert_array_equal(img[:], want)
    np.testing.assert_array_equal(img[13:17], want[13:17])
    assert len(list((out / "data" / "agentview_image" / "c").iterdir())) == 6  # ceil(27 / 5)


def _expect(src: Path, tmp_path: Path, pattern: str) -> None:
    out = tmp_path / "out.zarr"
    with pytest.raises(SourceError, match=pattern):
        import_hdf5(src, out)
    assert not out.exists()
    assert not list(tmp_path.glob(".out.zarr.partial-*"))


def test_bad_inputs(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    text = tmp_path / "notes.hdf5"
    text.write_text("not hdf5 at all")
    _expect(text, tmp_path, "not an HDF5 file")
    _expect(tmp_path / "missing.hdf5", tmp_path, "no such file")

    good = write_robomimic(tmp_path / "good.hdf5", {"demo_1": random_demo(rng, 30, size=64)})
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    _expect(truncated, tmp_path, "truncated or damaged")

    with h5py.File(tmp_path / "nodata.hdf5", "w") as f:
        f.create_dataset("x", data=[1])
    _expect(tmp_path / "nodata.hdf5", tmp_path, "no 'data' group")

    short = random_demo(rng, 5)
    short["actions"] = short["actions"][:4]
    _expect(
        write_robomimic(tmp_path / "len.hdf5", {"demo_1": short}),
        tmp_path,
        "demo_1: obs/agentview_image has 5 steps but actions has 4",
    )

    for bad in (np.nan, np.inf):
        demo = random_demo(rng, 5)
        demo["actions"][3, 2] = bad
        _expect(
            write_robomimic(tmp_path / "nan.hdf5", {"demo_1": random_demo(rng, 2), "demo_2": demo}),
            tmp_path,
            r"demo_2 step 3: actions holds NaN or inf",
        )

    _expect(
        write_robomimic(
            tmp_path / "zero.hdf5", {"demo_1": random_demo(rng, 3), "demo_3": random_demo(rng, 0)}
        ),
        tmp_path,
        "demo_3 has zero steps",
    )

    other = random_demo(rng, 3)
    del other["obs"]["object"]
    _expect(
        write_robomimic(tmp_path / "keys.hdf5", {"demo_1": random_demo(rng, 3), "demo_2": other}),
        tmp_path,
        "demo_2: obs/object is missing; keys that exist: agentview_image, robot0_eef_pos",
    )


@needs_realdata
@pytest.mark.parametrize(
    "name",
    [
        "robosuite_v1.4_Lift_demo.hdf5",
        "robosuite_v0.3_SawyerLift_demo.hdf5",
        "robosuite_v0.3_BaxterPegInHole_demo.hdf5",
    ],
)
def test_real_robosuite_files_are_refused_clearly(name: str, tmp_path: Path) -> None:
    src = tmp_path / name
    shutil.copy(REALDATA / "hdf5" / name, src)
    before = src.read_bytes()
    _expect(
        src,
        tmp_path,
        "raw robosuite demo file; observations must be extracted first.*dataset_states_to_obs",
    )
    assert src.read_bytes() == before  # inputs are never modified


def test_output_exists_needs_force(sample_h5: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.zarr"
    import_hdf5(sample_h5, out)
    with pytest.raises(StoreError, match="already exists; pass --force"):
        import_hdf5(sample_h5, out)
    import_hdf5(sample_h5, out, filter_key="valid", force=True)
    assert Store(out).episode_names == ["demo_3"]


def test_cli_import_inspect_and_errors(sample_h5: Path, tmp_path: Path, run_cli) -> None:
    out = tmp_path / "cli.zarr"
    rc, text, _ = run_cli(
        "import",
        "hdf5",
        sample_h5,
        out,
        "--camera",
        "robot0_eye_in_hand_image",
        "--lowdim",
        "robot0_eef_pos",
    )
    assert rc == 0 and out.exists()
    rc, text, _ = run_cli("inspect", out)
    assert rc == 0
    assert "imported store, schema v1, 3 episodes, 36 frames" in text
    assert "data/robot0_eye_in_hand_image" in text and "(36, 128, 128, 3)" in text
    rc, text, _ = run_cli("inspect", out, "--json")
    info = json.loads(text)
    assert info["arrays"]["data/action"]["shape"] == [36, 12]
    assert info["arrays"]["data/robot0_eye_in_hand_image"]["chunks"] == [1, 128, 128, 3]
    assert info["filter_keys"] == {"train": 2, "valid": 1}
    rc, _, err = run_cli("import", "hdf5", sample_h5, out)
    assert (
        rc == 2 and err.strip() == f"s2: error: {out}: already exists; pass --force to replace it"
    )
    rc, _, err = run_cli("inspect", tmp_path)
    assert rc == 2 and "not a zarr store" in err


@needs_realdata
def test_cli_exit_status_without_traceback(tmp_path: Path) -> None:
    src = REALDATA / "hdf5" / "robosuite_v1.4_Lift_demo.hdf5"

    def s2(*flags: str) -> subprocess.CompletedProcess[str]:
        cmd = [
            sys.executable,
            "-m",
            "pipeline.cli",
            *flags,
            "import",
            "hdf5",
            str(src),
            str(tmp_path / "x.zarr"),
        ]
        return subprocess.run(cmd, capture_output=True, text=True)

    res = s2()
    assert res.returncode == 2
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "dataset_states_to_obs" in res.stderr
    res = s2("--debug")
    assert res.returncode == 2 and "Traceback" in res.stderr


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


def test_robocasa_extras_are_ignored_and_obs_action_clash(tmp_path: Path) -> None:
    """A file like RoboCasa's own: states, next_obs, action_dict, rich ep_meta, 84 px cameras."""
    rng = np.random.default_rng(6)
    src = tmp_path / "robocasa.hdf5"
    with h5py.File(src, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "PnPCounterToCab", "type": 1})
        data.attrs["total"] = 9
        for i, n in [(0, 4), (1, 5)]:
            g = data.create_group(f"demo_{i}")
            g.attrs["model_file"] = "<mujoco/>"
            g.attrs["ep_meta"] = json.dumps({"lang": f"pick {i}", "layout_id": 3, "style_id": 1})
            g.create_dataset("states", data=rng.normal(size=(n, 40)))
            g.create_dataset("actions", data=rng.normal(size=(n, 12)))
            g.create_dataset("action_dict/abs_pos", data=rng.normal(size=(n, 3)))
            for grp in ("obs", "next_obs"):
                g.create_dataset(
                    f"{grp}/robot0_agentview_left_image",
                    data=rng.integers(0, 256, (n, 84, 84, 3), dtype=np.uint8),
                )
                g.create_dataset(f"{grp}/robot0_base_to_eef_pos", data=rng.normal(size=(n, 3)))
    out = tmp_path / "rc.zarr"
    import_hdf5(src, out)
    store = Store(out)
    assert store.data_keys() == ["action", "robot0_agentview_left_image", "robot0_base_to_eef_pos"]
    assert store.array("robot0_agentview_left_image").shape == (9, 84, 84, 3)
    assert store.meta_strings(schema.EPISODE_INSTRUCTION) == ["pick 0", "pick 1"]
    assert store.attrs["source"]["env_args"]["env_name"] == "PnPCounterToCab"

    clash = random_demo(rng, 3)
    clash["obs"]["action"] = rng.normal(size=(3, 7))
    _expect(
        write_robomimic(tmp_path / "clash.hdf5", {"demo_1": clash}),
        tmp_path,
        "obs/action would clash",
    )


def test_libero_and_robosuite_layouts(tmp_path: Path) -> None:
    """Cameras by their data (LIBERO's *_rgb), maps keep their dtype (robosuite depth and
    segmentation ids), the instruction from LIBERO's problem_info."""
    rng = np.random.default_rng(5)
    demos = {}
    for i, n in ((0, 4), (1, 3)):
        demos[f"demo_{i}"] = {
            "obs": {
                "agentview_rgb": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
                "eye_in_hand_rgb": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
                "ee_pos": rng.normal(size=(n, 3)),
                "agentview_depth": rng.random((n, 8, 8, 1)).astype(np.float32),
                "agentview_segmentation_instance": rng.integers(0, 40, (n, 8, 8, 1)).astype(
                    np.int32
                ),
            },
            "actions": rng.normal(size=(n, 7)),
        }
    src = write_robomimic(tmp_path / "libero.hdf5", demos)
    with h5py.File(src, "r+") as f:
        f["data"].attrs["problem_info"] = json.dumps(
            {"problem_name": "libero_tabletop", "language_instruction": "open the top drawer"}
        )
    report = import_hdf5(src, tmp_path / "o.zarr")
    store = Store(tmp_path / "o.zarr")
    assert report.cameras == ["agentview_rgb", "eye_in_hand_rgb"] == store.cameras()
    assert report.lowdim == ["ee_pos"] and store.attrs["lowdim"] == ["ee_pos"]
    assert report.maps == ["agentview_depth", "agentview_segmentation_instance"]
    seg = store.array("agentview_segmentation_instance")
    assert seg.dtype == np.int32 and seg.shape == (7, 8, 8, 1)
    expected = np.concatenate([d["obs"]["agentview_segmentation_instance"] for d in demos.values()])
    np.testing.assert_array_equal(seg[:], expected)
    assert store.array("agentview_depth").dtype == np.float32
    assert store.array("agentview_rgb").dtype == np.uint8
    assert store.meta_strings("meta/episode_instruction") == ["open the top drawer"] * 2


def test_unknown_filter_names_are_counted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(6)
    src = write_robomimic(
        tmp_path / "f.hdf5",
        {"demo_1": random_demo(rng, 3), "demo_2": random_demo(rng, 2)},
        masks={"train": ["demo_1", "demo_7", "demo_9"], "valid": ["demo_2"]},
    )
    report = import_hdf5(src, tmp_path / "o.zarr")
    assert report.filters["train"] == {
        "kept": 1,
        "unknown": ["demo_7", "demo_9"],
        "not_imported": 0,
    }
    assert "mask/train: 2 names are not demos in data ('demo_7' and 1 more)" in caplog.text
    store = Store(tmp_path / "o.zarr")
    assert store.filter_keys() == {"train": [0], "valid": [1]}
    assert store.attrs["import_report"]["filters"]["train"]["unknown"] == ["demo_7", "demo_9"]
    subset = import_hdf5(src, tmp_path / "v.zarr", filter_key="valid")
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
