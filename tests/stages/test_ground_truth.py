"""The ground-truth feature provider (`segment.method` / `depth.method`: ground_truth): the
values it stores, that its stores have the model-built stores' layout (so the same assemble@
runs on both), its provenance, robosuite-style files, and its refusals."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import yaml

from pipeline import schema
from pipeline.config import AssembleStage, Params, depth_stage, parse_params, segment_stage
from pipeline.errors import ConfigError, StoreError
from pipeline.execution import LocalExecutor
from pipeline.features.channels import normalize_depth
from pipeline.features.ground_truth import GroundTruthEncoder, disparity
from pipeline.preview import PreviewSource
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.assemble import build_dataset
from pipeline.stages.depth import STAGE as DEPTH_STAGE
from pipeline.stages.depth import build_depth
from pipeline.stages.runner import main as stage_main
from pipeline.stages.segment import STAGE as SEGMENT_STAGE
from pipeline.stages.segment import build_masks
from pipeline.store import Store
from tests.conftest import hdf5_source, write_robomimic

CAM = "robot0_agentview_left_image"
SEG = "robot0_agentview_left_segmentation_class"
DEPTH = "robot0_agentview_left_depth"


def _params(tiny: Path | None, method: str, **sections: Any) -> Params:
    data: dict[str, Any] = {
        "sources": {"s": {"kind": "hdf5", "path": "x.hdf5"}},
        "variants": {"v": {"source": "s", "prompt": "rice. bowl."}},
        "ray": {"enabled": False},
        "depth": {"method": method},
        "segment": {"method": method},
    }
    if tiny is not None:
        data["models"] = {"dir": str(tiny)}
    for key, value in sections.items():
        data[key] = {**data.get(key, {}), **value}
    return parse_params(data)


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("gt")
    write_sample_hdf5(root / "rice.hdf5", instance="rice", demos=3, seed=4, frames=9, size=48)
    import_hdf5(hdf5_source(root / "rice.hdf5"), root / "rice.zarr")
    return root / "rice.zarr"


@pytest.fixture(scope="module")
def gt_stores(imported: Path) -> dict[str, Path]:
    root, params = imported.parent, _params(None, "ground_truth")
    build_depth(depth_stage(params), imported, root / "gt_depth.zarr")
    build_masks(segment_stage(params, "v"), imported, root / "gt_mask.zarr")
    cfg = AssembleStage("v", "rice. bowl.", None)
    build_dataset(cfg, imported, root / "gt_depth.zarr", root / "gt_mask.zarr", root / "gt.zarr")
    return {
        "depth": root / "gt_depth.zarr",
        "mask": root / "gt_mask.zarr",
        "dataset": root / "gt.zarr",
    }


@pytest.mark.slow
def test_mask_is_the_prompt_classes_pixels_with_a_box_each(
    imported: Path, gt_stores: dict[str, Path]
) -> None:
    src, mask = Store(imported), Store(gt_stores["mask"], "mask")
    seg = src.array(SEG)[:][..., 0].astype(int)  # class ids: 0 table, 1 rice, 2 bowl, 3 spoon
    got = mask.array(schema.mask_key(CAM))[:]
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(got, np.where(np.isin(seg, [1, 2]), 255, 0))
    keys = schema.detection_keys(CAM)
    boxes, labels = mask.array(keys["boxes"])[:], mask.array(keys["labels"])[:]
    np.testing.assert_array_equal(mask.array(keys["count"])[:], 2)
    for f in (0, 13, 26):
        for j, cls in enumerate((1, 2)):
            ys, xs = np.nonzero(seg[f] == cls)
            np.testing.assert_array_equal(
                boxes[f, j], [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
            )
            assert labels[f, j] == j and mask.array(keys["scores"])[f, j] == 1.0
        assert (labels[f, 2:] == -1).all() and (boxes[f, 2:] == 0).all()
    used = mask.attrs["ground_truth_segmentation"][CAM]
    assert used == {"array": SEG, "kind": "class", "ids": {"rice": [1], "bowl": [2]}}


def test_depth_is_normalised_disparity(imported: Path, gt_stores: dict[str, Path], tmp_path: Path):
    src, depth = Store(imported), Store(gt_stores["depth"], "depth")
    metres = src.array(DEPTH)[:][..., 0]
    want = normalize_depth(1.0 / metres, "frame", 0.02, 0.98).astype(np.float16)
    got = depth.array(schema.depth_key(CAM))[:]
    assert got.dtype == np.float16 and got.shape == metres.shape
    np.testing.assert_array_equal(got, want)
    # The spoon, nearest the camera, is brightest; the table, farthest, darkest.
    seg = src.array(SEG)[0][..., 0]
    assert got[0][seg == 3].mean() > got[0][seg == 2].mean() > got[0][seg == 0].mean()
    params = _params(None, "ground_truth", depth={"normalize": "episode", "low": 0.0, "high": 1.0})
    build_depth(depth_stage(params), imported, tmp_path / "ep.zarr")
    per_ep = Store(tmp_path / "ep.zarr").array(schema.depth_key(CAM))[:]
    for i in range(src.n_episodes):
        sl = src.episode_slice(i)
        d = 1.0 / metres[sl]
        ref = ((d - d.min()) / (d.max() - d.min())).astype(np.float16)
        np.testing.assert_allclose(per_ep[sl].astype(np.float32), ref, atol=1e-3)


def _layout(store: Store) -> dict[str, tuple[tuple[int, ...], str]]:
    return {
        name: (tuple(a.shape), "str" if a.dtype.kind in "OTU" else str(a.dtype))
        for name, a in store.iter_arrays()
    }


@pytest.mark.slow
def test_same_layout_as_the_model_stores_and_never_passes_for_them(
    imported: Path, gt_stores: dict[str, Path], tiny: Path
) -> None:
    root, params = imported.parent, _params(tiny, "models")
    local = LocalExecutor()
    build_depth(depth_stage(params), imported, root / "m_depth.zarr", executor=local)
    build_masks(segment_stage(params, "v"), imported, root / "m_mask.zarr", executor=local)
    cfg = AssembleStage("v", "rice. bowl.", None)
    build_dataset(cfg, imported, root / "m_depth.zarr", root / "m_mask.zarr", root / "m.zarr")
    for kind, model_path in (
        ("depth", root / "m_depth.zarr"),
        ("mask", root / "m_mask.zarr"),
        ("dataset", root / "m.zarr"),
    ):
        gt, model = Store(gt_stores[kind], kind), Store(model_path, kind)
        assert _layout(gt) == _layout(model), kind
        assert gt.attrs["cameras"] == model.attrs["cameras"]
        assert gt.attrs["models"] == {} and gt.attrs["smoke_models"] is False
        assert model.attrs["models"] and model.attrs["smoke_models"] is True
        assert "ground_truth" not in model.attrs
    for kind in ("depth", "mask"):
        gt = Store(gt_stores[kind], kind)
        assert gt.attrs["ground_truth"] is True and gt.attrs["method"] == "ground_truth"
        assert (
            gt.attrs["params"][kind if kind == "depth" else "segment"]["method"] == "ground_truth"
        )
    ds = Store(gt_stores["dataset"], "dataset")
    assert ds.attrs["segment"]["method"] == ds.attrs["depth"]["method"] == "ground_truth"
    # A preview says which pictures are the simulator's truth and which the smoke models' noise.
    for kind, channels in (("depth", "depth"), ("mask", "mask"), ("dataset", "mask + depth")):
        assert f"GROUND TRUTH {channels} (the simulator's)" in PreviewSource(gt_stores[kind]).notes
    notes = PreviewSource(root / "m.zarr").notes
    assert "SMOKE MODELS - NOT MEANINGFUL" in notes and not any("GROUND" in n for n in notes)
    assert ds.attrs["classes"] == ["rice", "bowl"]
    z = ds.array(schema.spatial_semantic_key(CAM))[:]
    np.testing.assert_array_equal(
        z[:, 0], Store(gt_stores["mask"]).array(schema.mask_key(CAM))[:] / np.float32(255)
    )


def test_per_class_channels_and_max_detections(imported: Path, tmp_path: Path) -> None:
    params = _params(None, "ground_truth", segment={"per_class": True, "max_detections": 1})
    cfg = segment_stage(params, "v")
    build_masks(cfg, imported, tmp_path / "m.zarr")
    mask, src = Store(tmp_path / "m.zarr"), Store(imported)
    seg = src.array(SEG)[:][..., 0]
    per = mask.array(schema.per_class_key(CAM))[:]
    assert per.shape == (27, 2, 48, 48) and per.dtype == np.uint8
    np.testing.assert_array_equal(per[:, 0] == 255, seg == 1)
    np.testing.assert_array_equal(per[:, 1] == 255, seg == 2)
    assert mask.array(schema.detection_keys(CAM)["boxes"]).shape == (27, 1, 4)
    np.testing.assert_array_equal(mask.array(schema.detection_keys(CAM)["count"])[:], 1)


def test_robosuite_style_file_instance_segmentation(tmp_path: Path) -> None:
    """A robosuite export: (T, H, W, 1) int32 instance ids whose names env_args lists at its top
    level, two ids sharing a name, and z-buffer-like depth with a hole (0)."""
    rng = np.random.default_rng(2)
    n, h = 5, 16
    seg = rng.choice([0, 3, 5, 7], size=(n, h, h, 1)).astype(np.int32)
    depth = rng.uniform(0.9, 0.99, size=(n, h, h, 1)).astype(np.float32)
    depth[0, 0, 0, 0] = 0.0
    demo = {
        "obs": {
            "agentview_image": rng.integers(0, 256, (n, h, h, 3), dtype=np.uint8),
            "agentview_depth": depth,
            "agentview_segmentation_instance": seg,
            "robot0_eef_pos": rng.normal(size=(n, 3)),
        },
        "actions": rng.normal(size=(n, 7)),
    }
    names = {"0": "table", "3": "robot0", "5": "cube", "7": "cube"}
    src = write_robomimic(
        tmp_path / "rs.hdf5",
        {"demo_1": demo},
        env_args={"env_name": "Lift", "segmentation_classes": {"instance": names}},
    )
    import_hdf5(hdf5_source(src), tmp_path / "rs.zarr")
    data = parse_params(
        {
            "sources": {"rs": {"kind": "hdf5", "path": str(src)}},
            "variants": {"cube": {"source": "rs", "prompt": "Cube."}},
            "depth": {"method": "ground_truth", "low": 0.0, "high": 1.0},
            "segment": {"method": "ground_truth"},
        }
    )
    build_masks(segment_stage(data, "cube"), tmp_path / "rs.zarr", tmp_path / "m.zarr")
    got = Store(tmp_path / "m.zarr").array("agentview_mask")[:]
    np.testing.assert_array_equal(got == 255, np.isin(seg[..., 0], [5, 7]))
    build_depth(depth_stage(data), tmp_path / "rs.zarr", tmp_path / "d.zarr")
    d = Store(tmp_path / "d.zarr").array("agentview_depth")[:]
    assert d[0, 0, 0] == 0.0  # no return: as far as can be
    ref = GroundTruthEncoder({}, None, data.depth).depth(depth)
    np.testing.assert_array_equal(d, ref.astype(np.float16))
    np.testing.assert_array_equal(disparity(np.array([0.0, np.inf, np.nan, 2.0])), [0, 0, 0, 0.5])


@pytest.mark.slow
def test_refusals_name_the_fix(imported: Path, tmp_path: Path) -> None:
    params = _params(None, "ground_truth")
    cereal = parse_params(
        {
            "sources": {"s": {"kind": "hdf5", "path": "x.hdf5"}},
            "variants": {"v": {"source": "s", "prompt": "cereal. bowl."}},
            "segment": {"method": "ground_truth"},
        }
    )
    with pytest.raises(ConfigError) as err:
        build_masks(segment_stage(cereal, "v"), imported, tmp_path / "m.zarr")
    assert "variants.v.prompt ('cereal. bowl.')" in str(err.value)
    assert "no class for (its classes: table, rice, bowl, spoon)" in str(err.value)
    assert not (tmp_path / "m.zarr").exists()
    # An import without the ground truth (a low-dim selection that leaves it out).
    import_hdf5(
        hdf5_source(imported.parent / "rice.hdf5", lowdim=["robot0_eef_pos"]),
        tmp_path / "bare.zarr",
    )
    with pytest.raises(StoreError, match="no ground-truth depth data/robot0_agentview_left_depth"):
        build_depth(depth_stage(params), tmp_path / "bare.zarr", tmp_path / "d.zarr")
    with pytest.raises(StoreError, match="a `lowdim` list must name it"):
        build_masks(segment_stage(params, "v"), tmp_path / "bare.zarr", tmp_path / "m.zarr")
    # Segmentation whose class names the recording does not give.
    with h5py.File(imported.parent / "rice.hdf5") as f:
        demo = {
            "obs": {k: f[f"data/demo_1/obs/{k}"][()] for k in (f"{CAM}", SEG)},
            "actions": f["data/demo_1/actions"][()],
        }
    src = write_robomimic(tmp_path / "nonames.hdf5", {"demo_1": demo}, env_args={"type": 1})
    import_hdf5(hdf5_source(src), tmp_path / "nonames.zarr")
    with pytest.raises(StoreError, match="env_args name no 'class' classes"):
        build_masks(segment_stage(params, "v"), tmp_path / "nonames.zarr", tmp_path / "m.zarr")


def test_stage_scripts_take_the_method_from_params(imported: Path, tmp_path: Path) -> None:
    """The DVC stage scripts are unchanged: `segment.method` and `depth.method` are keys of the
    sections they already list; no weights are needed."""
    params = {
        "models": {"dir": str(tmp_path / "no-weights-here")},
        "sources": {"rice": {"kind": "hdf5", "path": "x.hdf5"}},
        "variants": {"rice": {"source": "rice", "prompt": "rice. bowl."}},
        "depth": {"method": "ground_truth"},
        "segment": {"method": "ground_truth"},
    }
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    common = ["--imported", str(imported), "--params", str(tmp_path / "params.yaml")]
    assert stage_main(DEPTH_STAGE, ["rice", *common, "--out", str(tmp_path / "d.zarr")]) == 0
    assert stage_main(SEGMENT_STAGE, ["rice", *common, "--out", str(tmp_path / "m.zarr")]) == 0
    assert Store(tmp_path / "m.zarr").attrs["ground_truth"] is True
    # With the models, the same stage fails on the missing weights, naming the fix.
    params["segment"] = {"method": "models"}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    assert stage_main(SEGMENT_STAGE, ["rice", *common, "--out", str(tmp_path / "m2.zarr")]) == 2


def test_cli_method_option(imported: Path, tmp_path: Path, run_cli: Any) -> None:
    (tmp_path / "defaults.yaml").write_text("{}\n")  # every section's defaults
    rc, out, _ = run_cli(
        "segment",
        imported,
        tmp_path / "m.zarr",
        "--prompt",
        "rice. spoon.",
        "--method",
        "ground_truth",
        "--params",
        tmp_path / "defaults.yaml",
    )
    assert rc == 0 and "0 robot0_agentview_left_image frames without detection" in out
    rc, _, _ = run_cli("depth", imported, tmp_path / "d.zarr", "--method", "ground_truth")
    attrs = json.loads(json.dumps(Store(tmp_path / "d.zarr").attrs["params"]))
    assert rc == 0 and attrs["depth"]["method"] == "ground_truth"
