"""`s2 export`: each format read back by its anchor's own reader (diffusion_policy's ReplayBuffer
calls under zarr 2, robomimic 0.3.0's SequenceDataset) and by `s2 import hdf5`, every value
compared with the dataset's; and what each export refuses, in one line, writing nothing."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import zarr

from pipeline import schema
from pipeline.exports import FORMATS, export
from pipeline.exports.robomimic import demo_names
from pipeline.sources.hdf5 import import_hdf5
from pipeline.store import Store
from tests.conftest import hdf5_source
from tests.exports.conftest import build_gt_dataset, read_with_robomimic, read_with_zarr2


def _expected(ds_path: Path) -> tuple[Store, Store, list[str]]:
    ds = Store(ds_path, "dataset")
    imported = Store(ds.input_path("imported"), "imported")  # type: ignore[arg-type]
    return ds, imported, [str(c) for c in ds.attrs["cameras"]]


@pytest.mark.slow
def test_diffusion_policy_round_trip_through_replay_buffer(
    gt_dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "dp.zarr"
    report = export("diffusion-policy", gt_dataset, out)
    ds, imported, cams = _expected(gt_dataset)
    assert report.episodes == 3 and report.frames == 27
    arrays, seen = read_with_zarr2(out, tmp_path / "dp.npz")
    assert seen["zarr"].startswith("2.")
    np.testing.assert_array_equal(arrays["meta/episode_ends"], ds.episode_ends)
    assert arrays["meta/episode_ends"].dtype == np.int64
    for cam in cams:
        key = schema.spatial_semantic_key(cam)
        got = arrays[f"data/{key}"]
        assert got.dtype == np.float16 and got.shape == (27, 48, 48, 2)
        np.testing.assert_array_equal(got, np.moveaxis(ds.read(f"data/{key}"), 1, -1))
        np.testing.assert_array_equal(arrays[f"data/{cam}"], imported.read(f"data/{cam}"))
        assert seen["arrays"][key]["chunks"] == [1, 48, 48, 2]
    for key in ds.vectors():
        np.testing.assert_array_equal(arrays[f"data/{key}"], ds.read(f"data/{key}"))
    assert set(arrays) == {"meta/episode_ends", *(f"data/{k}" for k in report.keys)}
    assert all(a["default_compressor"] for a in seen["arrays"].values())  # Blosc lz4, as theirs
    attrs = seen["attrs"]["s2_export"]
    assert attrs["episode_name"] == ds.episode_names == ["demo_1", "demo_2", "demo_3"]
    assert attrs["episode_instruction"] == ds.meta_strings(schema.EPISODE_INSTRUCTION)
    assert attrs["filter"] == ds.filter_keys() and attrs["format"] == "diffusion-policy"


def test_diffusion_policy_export_opens_as_zarr_2_here_too(gt_dataset: Path, tmp_path: Path) -> None:
    """Without .venv-zarr2: the layout as zarr 3 reads a format-2 group."""
    out = tmp_path / "dp.zarr"
    export("diffusion-policy", gt_dataset, out, rgb=False)
    root = zarr.open_group(out, mode="r", zarr_format=2)
    assert (out / ".zgroup").is_file() and not (out / "zarr.json").exists()
    ds, _, cams = _expected(gt_dataset)
    assert sorted(root["data"].array_keys()) == sorted(
        [schema.spatial_semantic_key(c) for c in cams] + ds.vectors()
    )
    meta = json.loads((out / "meta/episode_ends/.zarray").read_text())
    assert meta["compressor"] is None and meta["dtype"] == "<i8"


def _specs(cams: list[str], lowdim: list[str]) -> list[str]:
    specs = []
    for cam in cams:
        specs += [f"{cam}:rgb", f"{schema.mask_key(cam)}:depth", f"{schema.depth_key(cam)}:depth"]
    return specs + [f"{k}:low_dim" for k in lowdim if k != "action"]


@pytest.mark.slow
def test_robomimic_round_trip_through_sequence_dataset(gt_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "rm.hdf5"
    export("robomimic", gt_dataset, out)
    ds, imported, cams = _expected(gt_dataset)
    arrays, seen = read_with_robomimic(out, tmp_path / "rm.npz", _specs(cams, ds.vectors()))
    assert seen["robomimic"] == "0.3.0"
    assert seen["demos"] == ["demo_1", "demo_2", "demo_3"] and seen["lengths"] == [9, 9, 9]
    assert seen["samples"] == 27 and seen["sample_actions"] == [4, 12]
    assert seen["sample_rewards"] == [0.0] * 4 and seen["sample_dones"] == [0.0] * 4
    assert seen["filters"] == {"train": ["demo_1", "demo_2"], "valid": ["demo_3"]}
    for cam in cams:
        z = ds.read(f"data/{schema.spatial_semantic_key(cam)}")
        np.testing.assert_array_equal(arrays[schema.mask_key(cam)], z[:, 0, :, :, None])
        np.testing.assert_array_equal(arrays[schema.depth_key(cam)], z[:, 1, :, :, None])
        np.testing.assert_array_equal(arrays[cam], imported.read(f"data/{cam}"))
        assert seen["processed"][schema.mask_key(cam)] == [4, 1, 48, 48]  # its depth modality
    for key in ds.vectors():
        want = ds.read(f"data/{key}")
        np.testing.assert_array_equal(arrays["actions" if key == "action" else key], want)


def test_robomimic_round_trip_through_s2_import_hdf5(gt_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "rm.hdf5"
    export("robomimic", gt_dataset, out)
    import_hdf5(hdf5_source(out), tmp_path / "back.zarr")
    back = Store(tmp_path / "back.zarr", "imported")
    ds, imported, cams = _expected(gt_dataset)
    assert back.cameras() == imported.cameras() == cams
    np.testing.assert_array_equal(back.episode_ends, ds.episode_ends)
    assert back.episode_names == ds.episode_names
    assert back.meta_strings(schema.EPISODE_INSTRUCTION) == ds.meta_strings(
        schema.EPISODE_INSTRUCTION
    )
    assert back.filter_keys() == ds.filter_keys()
    for cam in cams:
        np.testing.assert_array_equal(back.read(f"data/{cam}"), imported.read(f"data/{cam}"))
        z = ds.read(f"data/{schema.spatial_semantic_key(cam)}")
        np.testing.assert_array_equal(back.read(f"data/{schema.depth_key(cam)}")[..., 0], z[:, 1])
        np.testing.assert_array_equal(back.read(f"data/{schema.mask_key(cam)}")[..., 0], z[:, 0])
    for key in ds.vectors():
        np.testing.assert_array_equal(back.read(f"data/{key}"), ds.read(f"data/{key}"))


def test_demo_names_keep_demo_numbers_or_number_by_position() -> None:
    assert demo_names(["demo_1", "demo_2", "demo_10"]) == ["demo_1", "demo_2", "demo_10"]
    assert demo_names(["demo_2", "demo_1"]) == ["demo_0", "demo_1"]  # robomimic would reorder
    assert demo_names(["run_a", "run_b"]) == ["demo_0", "demo_1"]
    assert demo_names(["demo_1", "demo_1"]) == ["demo_0", "demo_1"]


@pytest.mark.parametrize("fmt,name", [("diffusion-policy", "o.zarr"), ("robomimic", "o.hdf5")])
def test_refusals_are_one_line_and_write_nothing(
    fmt: str, name: str, gt_dataset: Path, tmp_path: Path, run_cli
) -> None:
    out = tmp_path / name
    rc, _, err = run_cli("export", gt_dataset, "--to", fmt, out)
    assert rc == 0
    before = sorted(p.name for p in tmp_path.iterdir())
    rc, _, err = run_cli("export", gt_dataset, "--to", fmt, out)
    assert rc == 2 and "already exists; pass --force" in err and err.count("\n") == 1
    rc, _, err = run_cli("export", gt_dataset, "--to", fmt, out, "--force")  # ours: replaced
    assert rc == 0
    foreign = tmp_path / ("foreign" + out.suffix)
    foreign.mkdir() if out.suffix == ".zarr" else foreign.write_bytes(b"x" * 10)
    (foreign / "x").write_text("mine") if foreign.is_dir() else None
    rc, _, err = run_cli("export", gt_dataset, "--to", fmt, foreign, "--force")
    assert rc == 2 and "not something s2-pipeline wrote" in err
    other = "robomimic" if fmt == "diffusion-policy" else "diffusion-policy"
    rc, _, err = run_cli("export", gt_dataset, "--to", other, out, "--force")  # not its format
    assert rc == 2 and f"replaces only a {other} export" in err
    rc, _, err = run_cli("export", gt_dataset, "--to", fmt, gt_dataset / name)
    assert rc == 2 and "lies inside the input" in err
    rc, _, err = run_cli("export", gt_dataset.parent / "rice.zarr", "--to", fmt, tmp_path / "n")
    assert rc == 2 and "expected a 'dataset' store" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*before, foreign.name])


@pytest.mark.slow
def test_missing_imported_store_is_refused_unless_no_rgb(
    gt_dataset: Path, tmp_path: Path, run_cli
) -> None:
    """A dataset pulled without its imported store: refused with the fix; --no-rgb exports the
    features, low-dim and actions."""
    (tmp_path / "src").mkdir()
    alone = build_gt_dataset(tmp_path / "src", demos=2, frames=4, size=32)
    (tmp_path / "src" / "rice.zarr").rename(tmp_path / "src" / "moved.zarr")
    for fmt, name in (("diffusion-policy", "o.zarr"), ("robomimic", "o.hdf5")):
        rc, _, err = run_cli("export", alone, "--to", fmt, tmp_path / name)
        assert rc == 2 and "which is not here" in err and "--no-rgb" in err
        assert not (tmp_path / name).exists()
        rc, _, err = run_cli("export", alone, "--to", fmt, tmp_path / name, "--no-rgb")
        assert rc == 0, err
    with h5py.File(tmp_path / "o.hdf5") as f:
        assert "robot0_eye_in_hand_image" not in f["data/demo_1/obs"]
        assert "robot0_eye_in_hand_mask" in f["data/demo_1/obs"]


def test_every_format_is_a_choice_and_lerobot_says_when_it_is_not_built(
    gt_dataset: Path, tmp_path: Path, run_cli
) -> None:
    assert list(FORMATS) == ["diffusion-policy", "robomimic", "lerobot"]
    try:
        import pipeline.exports.lerobot  # noqa: F401
    except ModuleNotFoundError:
        rc, _, err = run_cli("export", gt_dataset, "--to", "lerobot", tmp_path / "lr")
        assert rc == 2 and "not in this build" in err and not (tmp_path / "lr").exists()


def test_diffusion_policy_chunks_across_episodes_and_a_padded_last_chunk(
    gt_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Low-dim chunks of 4 rows over episodes of 9: chunks span episodes, the last one (27 =
    6 x 4 + 3) is padded as zarr 2 pads it, and zarr reads back exactly the dataset's rows."""
    from pipeline.exports import diffusion_policy

    monkeypatch.setattr(diffusion_policy, "VECTOR_CHUNK_ROWS", 4)
    out = tmp_path / "dp.zarr"
    export("diffusion-policy", gt_dataset, out, rgb=False)
    ds = Store(gt_dataset, "dataset")
    root = zarr.open_group(out, mode="r", zarr_format=2)
    for key in ds.vectors():
        assert root[f"data/{key}"].chunks[0] == 4
        assert sorted(p.name for p in (out / "data" / key).iterdir() if p.name[0] != ".") == [
            f"{i}.0" for i in range(7)
        ]
        np.testing.assert_array_equal(root[f"data/{key}"][:], ds.read(f"data/{key}"))
