"""The derived stages as library calls and commands, in this process (no Ray): the values they
store, their provenance, their refusals, variants in params.yaml, and previews."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from PIL import Image

from pipeline import schema
from pipeline.config import (
    AssembleStage,
    DepthConfig,
    ModelsConfig,
    SegmentConfig,
    load_params,
    parse_params,
    segment_stage,
)
from pipeline.config.edit import add_variant
from pipeline.errors import ConfigError, StoreError
from pipeline.execution import LocalExecutor
from pipeline.features.channels import normalize_depth, stored_mask
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.assemble import build_dataset
from pipeline.stages.depth import STAGE as DEPTH_STAGE
from pipeline.stages.depth import build_depth
from pipeline.stages.runner import main as stage_main
from pipeline.stages.segment import STAGE as SEGMENT_STAGE
from pipeline.stages.segment import build_masks
from pipeline.store import Store, stats
from tests.agreement import assert_depth_agrees
from tests.conftest import hdf5_source

CAM = "robot0_eye_in_hand_image"
LOCAL = LocalExecutor()


def _params(tiny: Path, **sections: object) -> object:
    data = {
        "models": {"dir": str(tiny)},
        "sources": {"rice": {"kind": "hdf5", "path": "x.hdf5"}},
        "variants": {"rice": {"source": "rice", "prompt": "rice. bowl."}},
        "ray": {"enabled": False, "frames_per_task": 5},
        **sections,
    }
    return parse_params(data)


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("derived")
    write_sample_hdf5(root / "rice.hdf5", instance="rice", demos=2, seed=5, frames=7)
    import_hdf5(
        hdf5_source(root / "rice.hdf5", cameras=[CAM, "robot0_agentview_left_image"]),
        root / "rice.zarr",
    )
    return root / "rice.zarr"


@pytest.fixture(scope="module")
def built(imported: Path, tiny: Path) -> dict[str, Path]:
    from pipeline.config import depth_stage

    params = _params(tiny)
    root = imported.parent
    build_depth(depth_stage(params), imported, root / "depth.zarr", executor=LOCAL)  # type: ignore[arg-type]
    build_masks(segment_stage(params, "rice"), imported, root / "mask.zarr", executor=LOCAL)  # type: ignore[arg-type]
    cfg = AssembleStage("rice", "rice. bowl.", None)
    build_dataset(cfg, imported, root / "depth.zarr", root / "mask.zarr", root / "ds.zarr")
    return {"depth": root / "depth.zarr", "mask": root / "mask.zarr", "dataset": root / "ds.zarr"}


@pytest.mark.slow
def test_depth_store_holds_the_encoders_depth(imported: Path, built: dict[str, Path], tiny: Path):
    src, depth = Store(imported), Store(built["depth"], "depth")
    assert depth.attrs["cameras"] == [CAM, "robot0_agentview_left_image"]
    enc = SpatialSemanticEncoder(ModelsConfig(dir=str(tiny)), None, DepthConfig())
    got = depth.array(schema.depth_key(CAM))[:]
    assert got.dtype == np.float16 and got.shape == (14, 128, 128)
    for i in range(src.n_episodes):  # the stage batches each episode from its first frame
        sl = src.episode_slice(i)
        np.testing.assert_array_equal(got[sl], enc.depth(src.array(CAM)[sl]).astype(np.float16))
    assert depth.episode_names == src.episode_names
    assert depth.attrs["models"]["depth"]["smoke"] is True
    assert depth.attrs["inputs"]["imported"]["source_sha256"] == src.attrs["source"]["sha256"]


@pytest.mark.slow
def test_per_episode_depth_is_normalised_over_each_episode(
    imported: Path, tiny: Path, tmp_path: Path
) -> None:
    from pipeline.config import depth_stage

    params = _params(tiny, depth={"normalize": "episode"})
    build_depth(depth_stage(params), imported, tmp_path / "d.zarr", executor=LOCAL)  # type: ignore[arg-type]
    src = Store(imported)
    enc = SpatialSemanticEncoder(ModelsConfig(dir=str(tiny)), None, DepthConfig())
    got = Store(tmp_path / "d.zarr").array(schema.depth_key(CAM))[:]
    for i in range(src.n_episodes):
        sl = src.episode_slice(i)
        raw = enc.disparity(src.array(CAM)[sl])
        want = normalize_depth(raw, "episode").astype(np.float16)
        np.testing.assert_array_equal(got[sl], want)


def test_mask_store_holds_fused_masks_and_detections(
    imported: Path, built: dict[str, Path], tiny: Path
) -> None:
    src, mask = Store(imported), Store(built["mask"], "mask")
    enc = SpatialSemanticEncoder(ModelsConfig(dir=str(tiny)), SegmentConfig(), None)
    keys = schema.detection_keys(CAM)
    for i in range(src.n_episodes):  # the stage batches each episode from its first frame
        sl = src.episode_slice(i)
        res = enc.masks(src.array(CAM)[sl], "rice. bowl.")
        np.testing.assert_array_equal(mask.array(schema.mask_key(CAM))[sl], stored_mask(res.mask))
        np.testing.assert_array_equal(mask.array(keys["count"])[sl], res.counts)
        np.testing.assert_array_equal(mask.array(keys["labels"])[sl], res.labels)
        np.testing.assert_array_equal(mask.array(keys["boxes"])[sl], res.boxes)
        np.testing.assert_array_equal(mask.array(keys["scores"])[sl], res.scores)
    assert mask.array(keys["boxes"]).shape == (14, 16, 4)
    assert mask.attrs["prompt"] == "rice. bowl." and mask.attrs["classes"] == ["rice", "bowl"]
    assert mask.attrs["params"]["segment"]["box_threshold"] == 0.35


@pytest.mark.slow
def test_model_stores_do_not_depend_on_how_episodes_are_cut_into_tasks(
    tmp_path: Path, tiny: Path
) -> None:
    """Work items start at whole model batches of their episode, so every frame meets the same
    batch whatever `ray.frames_per_task` is: the stores are the same bytes (one machine, one
    thread count), not merely close."""
    from pipeline.config import depth_stage

    write_sample_hdf5(
        tmp_path / "r.hdf5", demos=2, seed=4, frames=7, cameras=["robot0_eye_in_hand"], size=48
    )
    import_hdf5(hdf5_source(tmp_path / "r.hdf5"), tmp_path / "r.zarr")
    arrays: list[dict[str, np.ndarray]] = []
    for per_task in (1, 3, 64):  # items of 2, 2 and 7 frames: batches [0,2) [2,4) [4,6) [6,7)
        params = _params(
            tiny,
            depth={"batch_size": 2},
            segment={"batch_size": 2, "box_threshold": 0.0, "max_detections": 3},
            ray={"enabled": False, "frames_per_task": per_task},
        )
        d, m = tmp_path / f"d{per_task}.zarr", tmp_path / f"m{per_task}.zarr"
        build_depth(depth_stage(params), tmp_path / "r.zarr", d, executor=LOCAL)  # type: ignore[arg-type]
        build_masks(segment_stage(params, "rice"), tmp_path / "r.zarr", m, executor=LOCAL)  # type: ignore[arg-type]
        arrays.append({k: Store(p).read(k) for p in (d, m) for k in Store(p).data_keys()})
    assert arrays[0][schema.mask_key(CAM)].any()  # box threshold 0: the tiny detector finds boxes
    for other in arrays[1:]:
        assert other.keys() == arrays[0].keys()
        for key, value in arrays[0].items():
            np.testing.assert_array_equal(other[key], value, err_msg=key)


def test_dataset_is_self_contained(imported: Path, built: dict[str, Path]) -> None:
    src, ds = Store(imported), Store(built["dataset"], "dataset")
    depth, mask = Store(built["depth"]), Store(built["mask"])
    for cam in (CAM, "robot0_agentview_left_image"):
        z = ds.array(schema.spatial_semantic_key(cam))[:]
        assert z.shape == (14, 2, 128, 128) and z.dtype == np.float16
        np.testing.assert_array_equal(z[:, 1], depth.array(schema.depth_key(cam))[:])
        m = mask.array(schema.mask_key(cam))[:]
        np.testing.assert_array_equal(z[:, 0], (m / np.float32(255)).astype(np.float16))
    for key in ("action", "robot0_eef_pos", "robot0_gripper_qpos"):
        np.testing.assert_array_equal(ds.array(key)[:], src.array(key)[:])
        rows = src.array(key)[:].astype(np.float64)
        agg = stats.aggregate(ds.stats(key))
        np.testing.assert_allclose(agg["mean"], rows.mean(axis=0), atol=1e-9)
        np.testing.assert_allclose(agg["std"], rows.std(axis=0), atol=1e-7)
        np.testing.assert_array_equal(agg["min"], rows.min(axis=0))
        one = stats.aggregate(ds.stats(key), episodes=[1])  # a subset needs no pass over frames
        np.testing.assert_allclose(one["mean"], rows[7:].mean(axis=0), atol=1e-9)
    assert CAM not in ds.data_keys()  # RGB stays in the imported store
    assert ds.filter_keys() == src.filter_keys() and ds.episode_names == src.episode_names
    assert ds.meta_strings(schema.EPISODE_INSTRUCTION) == src.meta_strings(
        schema.EPISODE_INSTRUCTION
    )
    assert set(ds.attrs["inputs"]) == {"imported", "depth", "mask"}
    assert (
        ds.attrs["segment"]["box_threshold"] == 0.35 and ds.attrs["depth"]["normalize"] == "frame"
    )
    assert ds.attrs["channels"] == ["mask", "depth"]


@pytest.mark.slow
def test_assemble_refuses_stores_of_another_recording(
    imported: Path, built: dict[str, Path], tmp_path: Path, tiny: Path
) -> None:
    write_sample_hdf5(tmp_path / "other.hdf5", instance="cereal", demos=2, seed=9, frames=7)
    import_hdf5(hdf5_source(tmp_path / "other.hdf5", cameras=[CAM]), tmp_path / "other.zarr")
    cfg = AssembleStage("rice", "rice. bowl.", None)
    with pytest.raises(StoreError, match=r"was computed from the imported store .*, not from"):
        build_dataset(cfg, tmp_path / "other.zarr", built["depth"], built["mask"], tmp_path / "o")
    # The same recording imported again, lossily: same sha256, same episodes, other frames.
    raw = Path(Store(imported).attrs["source"]["path"])
    import_hdf5(
        hdf5_source(raw, cameras=[CAM], storage={"images": "h264"}), tmp_path / "lossy.zarr"
    )
    lossy = Store(tmp_path / "lossy.zarr")
    assert lossy.attrs["source"]["sha256"] == Store(imported).attrs["source"]["sha256"]
    with pytest.raises(StoreError, match=r"\(content [0-9a-f]{12}\), not from .*lossy\.zarr"):
        build_dataset(cfg, tmp_path / "lossy.zarr", built["depth"], built["mask"], tmp_path / "o")
    imported = Path(Store(built["depth"]).attrs["inputs"]["imported"]["path"])
    with pytest.raises(StoreError, match=r"segmented with the prompt 'rice\. bowl\.'"):
        build_dataset(
            AssembleStage("rice", "cereal.", None),
            imported,
            built["depth"],
            built["mask"],
            tmp_path / "o",
        )
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_a_prompt_that_finds_nothing_gives_zero_masks_and_a_count(
    imported: Path, tiny: Path, tmp_path: Path, run_cli
) -> None:
    (tmp_path / "defaults.yaml").write_text("{}\n")  # every section's defaults
    rc, out, err = run_cli(
        "segment",
        imported,
        tmp_path / "m.zarr",
        "--prompt",
        "rice.",
        "--local",
        "--models-dir",
        tiny,
        "--box-threshold",
        "1.0",
        "--params",
        tmp_path / "defaults.yaml",
    )
    assert rc == 0, err
    assert "14 robot0_eye_in_hand_image frames without detection" in out
    mask = Store(tmp_path / "m.zarr", "mask")
    assert not mask.array(schema.mask_key(CAM))[:].any()
    assert mask.attrs["frames_without_detection"] == {CAM: 14, "robot0_agentview_left_image": 14}


def _stage_repo(tmp_path: Path, params: str) -> Path:
    (tmp_path / "params.yaml").write_text(params)
    return tmp_path / "params.yaml"


BAD = [
    (
        "variants: {v: {source: nope, prompt: rice.}}\nsources: {}",
        "variants.v.source is 'nope', which is not in sources",
    ),
    ("variants: {Bad Name: {source: s, prompt: rice.}}", "variant name 'Bad Name' is not allowed"),
    ("variants: {v: {source: s, prompt: ''}}", "variants.v.prompt is ''; it must name a class"),
    ("variants: {v: {source: s, prompt: ' . . '}}", "variants.v.prompt is ' . . '"),
    ("models: {dir: NOWHERE}\nvariants: {v: {source: s, prompt: rice.}}", "does not exist"),
]


@pytest.mark.parametrize(("params", "message"), BAD)
def test_bad_variants_are_one_line_exit_2_and_nothing_written(
    params: str, message: str, imported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = params if "sources" in params else params + "\nsources: {s: {kind: hdf5, path: x}}"
    text = text.replace("NOWHERE", str(tmp_path / "no-models"))
    file = _stage_repo(tmp_path, text)
    out = tmp_path / "features" / "mask.zarr"
    argv = ["v", "--imported", str(imported), "--out", str(out), "--params", str(file)]
    assert stage_main(SEGMENT_STAGE, argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("segment@v: error: ")
    assert message in err, err
    assert not out.exists() and not list(out.parent.glob(".*")) if out.parent.exists() else True


def test_a_source_without_camera_is_refused(tmp_path: Path, tiny: Path, capsys) -> None:
    write_sample_hdf5(tmp_path / "r.hdf5", demos=1, frames=4)
    import_hdf5(hdf5_source(tmp_path / "r.hdf5", cameras=[]), tmp_path / "lowdim.zarr")
    text = (
        f"models: {{dir: {tiny}}}\nray: {{enabled: false}}\nsources: {{s: {{kind: hdf5, path: r}}}}"
    )
    params = _stage_repo(tmp_path, text)
    argv = ["s", "--imported", str(tmp_path / "lowdim.zarr"), "--out", str(tmp_path / "d.zarr")]
    assert stage_main(DEPTH_STAGE, [*argv, "--params", str(params)]) == 2
    err = capsys.readouterr().err
    assert "lowdim.zarr: has no camera array" in err and "import a source with a camera" in err
    assert not (tmp_path / "d.zarr").exists()


def test_variant_add_keeps_comments_and_refuses_bad_edits(tmp_path: Path) -> None:
    text = (
        "# top comment\nsources:\n  s: {kind: hdf5, path: x.hdf5}  # the rice file\n"
        "variants:   # prompts\n  rice: {source: s, prompt: rice. bowl.}\n"
    )
    file = tmp_path / "params.yaml"
    file.write_text(text)
    entry = add_variant(file, "cereal", prompt="cereal. bowl.", from_variant="rice")
    assert entry == {"source": "s", "prompt": "cereal. bowl."}
    new = file.read_text()
    assert new.startswith(text) and "  cereal: {source: s, prompt: cereal. bowl.}\n" in new
    assert load_params(file).variants["cereal"].prompt == "cereal. bowl."
    for kwargs, message in [
        ({"name": "cereal", "prompt": "x."}, "exists"),
        ({"name": "Bad!", "prompt": "x."}, "not allowed"),
        ({"name": "n", "prompt": " . "}, "must name a class"),
        ({"name": "n", "prompt": "x.", "source": "nope"}, "not in sources"),
        ({"name": "n", "prompt": "x.", "from_variant": "nope"}, "no such variant"),
        ({"name": "n", "prompt": "x."}, "--from VARIANT or --source S"),
    ]:
        name = str(kwargs.pop("name"))
        with pytest.raises(ConfigError, match=message):
            add_variant(file, name, **kwargs)  # type: ignore[arg-type]
        assert file.read_text() == new  # untouched
    assert list(tmp_path.iterdir()) == [file]  # no temporary file left


def test_preview_png_and_mp4(built: dict[str, Path], tmp_path: Path, run_cli) -> None:
    rc, out, err = run_cli(
        "preview", built["dataset"], "--out", tmp_path / "p.png", "--frames", "3"
    )
    assert rc == 0, err
    with Image.open(tmp_path / "p.png") as im:  # 3 panels of 128 px scaled to 256, 3 rows
        assert im.size == (3 * 256, 14 + 3 * (256 + 14))
    rc, out, err = run_cli(
        "preview",
        built["dataset"],
        "--episode",
        "1",
        "--out",
        tmp_path / "e.mp4",
        "--camera",
        "robot0_agentview_left_image",
    )
    assert rc == 0 and "7 frames" in out
    video = cv2.VideoCapture(str(tmp_path / "e.mp4"))
    n = 0
    while video.read()[0]:
        n += 1
    assert n == 7
    rc, _, err = run_cli("preview", built["dataset"], "--out", tmp_path / "p.jpg")
    assert rc == 2 and "a grid preview is a .png" in err
    rc, _, err = run_cli("preview", built["dataset"], "--episode", "9", "--out", tmp_path / "x.mp4")
    assert rc == 2 and "has 2 episodes" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.mp4", "p.png"]


@pytest.mark.slow
def test_build_commands_match_the_library(
    imported: Path, built: dict[str, Path], tiny: Path, tmp_path: Path, run_cli
) -> None:
    none = tmp_path / "defaults.yaml"
    none.write_text("{}\n")  # every section's defaults (a missing --params file is refused)
    rc, out, err = run_cli(
        "depth", imported, tmp_path / "d.zarr", "--local", "--models-dir", tiny, "--params", none
    )
    assert rc == 0 and "2 episodes, 14 frames" in out, err
    key = schema.depth_key(CAM)
    # `--local` runs at the stages' thread count (`model_threads`), the fixture at this
    # process's: the same batches, so equal within the stated tolerance (exact where they match).
    assert_depth_agrees(
        Store(tmp_path / "d.zarr").array(key)[:], Store(built["depth"]).array(key)[:]
    )
    rc, _, err = run_cli(
        "depth", imported, tmp_path / "d.zarr", "--local", "--models-dir", tiny, "--params", none
    )
    assert rc == 2 and "already exists" in err
    rc, _, err = run_cli(
        "segment",
        imported,
        tmp_path / "m.zarr",
        "--prompt",
        "rice.",
        "--box-threshold",
        "5",
        "--local",
        "--models-dir",
        tiny,
        "--params",
        none,
    )
    assert rc == 2 and "box_threshold is 5.0; it must be between 0.0 and 1.0" in err
    rc, out, err = run_cli(
        "assemble",
        tmp_path / "ds.zarr",
        "--imported",
        imported,
        "--depth",
        built["depth"],
        "--mask",
        built["mask"],
    )
    assert rc == 0, err
    info = json.loads(run_cli("inspect", tmp_path / "ds.zarr", "--json")[1])
    assert info["kind"] == "dataset" and info["attributes"]["variant"] == "rice"
    assert yaml.safe_load(json.dumps(info["attributes"]["prompt"])) == "rice. bowl."
