"""HDF5 import: other layouts (LIBERO, robosuite, RoboCasa extras), every bad input we know of,
and the command line's errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline import schema
from pipeline.errors import SourceError
from pipeline.sources.hdf5 import import_hdf5
from pipeline.store import Store
from tests.conftest import REALDATA, hdf5_source, needs_realdata, random_demo, write_robomimic


def _expect(src: Path, tmp_path: Path, pattern: str) -> None:
    out = tmp_path / "out.zarr"
    with pytest.raises(SourceError, match=pattern):
        import_hdf5(hdf5_source(src), out)
    assert not out.exists()
    assert not list(tmp_path.glob(".out.zarr.partial-*"))


def test_camera_dtype_checked_in_every_demo(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    other = random_demo(rng, 3)
    other["obs"]["agentview_image"] = other["obs"]["agentview_image"].astype(np.float32) / 255
    src = write_robomimic(tmp_path / "f.hdf5", {"demo_1": random_demo(rng, 3), "demo_2": other})
    _expect(src, tmp_path, "demo_2: camera agentview_image is float32; expected uint8")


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
    rows = info["attributes"]["storage"]["data/robot0_eye_in_hand_image"]["chunk_rows"]
    assert info["arrays"]["data/robot0_eye_in_hand_image"]["chunks"] == [rows, 128, 128, 3]
    assert info["filter_keys"] == {"train": 2, "valid": 1}
    rc, _, err = run_cli("import", "hdf5", sample_h5, out)
    assert (
        rc == 2 and err.strip() == f"s2: error: {out}: already exists; pass --force to replace it"
    )
    rc, _, err = run_cli("inspect", tmp_path)
    assert rc == 2 and "not a zarr store" in err


@needs_realdata
@pytest.mark.slow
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
    import_hdf5(hdf5_source(src), out)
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
    report = import_hdf5(hdf5_source(src), tmp_path / "o.zarr")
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
