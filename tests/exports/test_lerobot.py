"""`s2 export --to lerobot` and `s2 import lerobot`: the files against the LeRobot v3.0 layout
(read with pyarrow, pandas and PyAV, as lerobot reads them), statistics against numpy, the
round trip (mask, depth, state and action exact; RGB through AV1 within a stated PSNR), and the
refusals. lerobot itself cannot be installed beside this venv (its wheels pin an older torch):
`benchmarks/export.py --check lerobot` runs that check where it can be."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from PIL import Image

from pipeline import schema
from pipeline.config import (
    AssembleStage,
    LerobotSourceConfig,
    depth_stage,
    parse_params,
    segment_stage,
)
from pipeline.errors import StoreError
from pipeline.execution import LocalExecutor
from pipeline.exports import lerobot_stats as st
from pipeline.exports.lerobot import export_lerobot
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources import import_source
from pipeline.sources.hdf5 import import_hdf5
from pipeline.sources.lerobot import layout as lr
from pipeline.stages.assemble import build_dataset
from pipeline.stages.chain import build_variant
from pipeline.stages.depth import build_depth
from pipeline.stages.segment import build_masks
from pipeline.store import Store
from tests.conftest import hdf5_source

FPS = 20
MIN_PSNR = 28.0  # dB: AV1 at lerobot's crf 30 on the 64 px synthetic scene (measured ~30-31)
DEMOS, FRAMES, SIZE = 3, 9, 64


def build_dataset_store(root: Path, size: int = SIZE, demos: int = DEMOS) -> Path:
    """sample HDF5 -> import -> ground-truth depth and masks -> assembled dataset."""
    root.mkdir(parents=True, exist_ok=True)
    raw = write_sample_hdf5(root / "rice.hdf5", demos=demos, seed=4, frames=FRAMES, size=size)
    imported = root / "rice.zarr"
    import_hdf5(hdf5_source(raw), imported)
    params = parse_params(
        {
            "sources": {"s": {"kind": "hdf5", "path": str(raw)}},
            "variants": {"v": {"source": "s", "prompt": "rice. bowl."}},
            "ray": {"enabled": False},
            "depth": {"method": "ground_truth"},
            "segment": {"method": "ground_truth"},
        }
    )
    build_depth(depth_stage(params), imported, root / "depth.zarr")
    build_masks(segment_stage(params, "v"), imported, root / "mask.zarr")
    cfg = AssembleStage("v", "rice. bowl.", None)
    build_dataset(cfg, imported, root / "depth.zarr", root / "mask.zarr", root / "ds.zarr")
    return root / "ds.zarr"


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("lerobot")
    dataset = build_dataset_store(root)
    out = root / "export"
    report = export_lerobot(dataset, out, fps=FPS)
    assert (report.episodes, report.frames, report.fps) == (DEMOS, DEMOS * FRAMES, FPS)
    return dataset, out


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 10 * np.log10(255**2 / mse)


@pytest.mark.slow
def test_files_follow_the_v3_layout(exported: tuple[Path, Path]) -> None:
    dataset, out = exported
    ds = Store(dataset)
    info = json.loads((out / lr.INFO).read_text())
    n = DEMOS * FRAMES
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (DEMOS, n, 1)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    cams = [schema.camera_base(c) for c in ds.attrs["cameras"]]
    for base in cams:
        assert feats[lr.rgb_key(base)]["dtype"] == "video"
        assert feats[lr.rgb_key(base)]["shape"] == [SIZE, SIZE, 3]
        assert feats[lr.mask_key(base)] == {
            "dtype": "image",
            "shape": [SIZE, SIZE, 1],
            "names": ["height", "width", "channels"],
        }
        assert feats[lr.depth_key(base)]["info"] == {"is_depth_map": True}
    for key, ft in lr.DEFAULT_FEATURES.items():
        assert feats[key] == ft
    lowdim = [k for k in ds.attrs["lowdim"] if k != "action"]
    width = sum(int(np.prod(ds.array(k).shape[1:])) for k in lowdim)
    assert feats["observation.state"]["shape"] == [width]
    assert len(feats["observation.state"]["names"]) == width

    # data: one row per frame, every non-video feature, in feature order
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    want = [k for k, f in feats.items() if f["dtype"] != "video"]
    assert table.column_names == want
    assert table.num_rows == n
    assert table.column("index").to_pylist() == list(range(n))
    frames = table.column("frame_index").to_pylist()
    assert frames == [i % FRAMES for i in range(n)]
    ts = np.asarray(table.column("timestamp").to_numpy())
    assert ts.dtype == np.float32 and np.allclose(ts, np.asarray(frames) / FPS)
    mask0 = table.column(lr.mask_key(cams[0]))[0].as_py()
    assert set(mask0) == {"bytes", "path"}
    assert Image.open(io.BytesIO(mask0["bytes"])).format == "PNG"

    # episodes: where each episode's rows and video spans are
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(DEMOS))
    for i, e in enumerate(eps):
        assert (e["dataset_from_index"], e["dataset_to_index"]) == (i * FRAMES, (i + 1) * FRAMES)
        assert e["length"] == FRAMES and e["tasks"] == [
            ds.meta_strings(schema.EPISODE_INSTRUCTION)[i]
        ]
        assert (e["data/chunk_index"], e["data/file_index"]) == (0, 0)
        for base in cams:
            p = f"videos/{lr.rgb_key(base)}/"
            assert e[p + "from_timestamp"] == pytest.approx(i * FRAMES / FPS)
            assert e[p + "to_timestamp"] == pytest.approx((i + 1) * FRAMES / FPS)
        assert e[f"stats/{lr.ACTION}/count"] == [FRAMES]

    tasks = pd.read_parquet(out / lr.TASKS)
    assert list(tasks.index) == [eps[0]["tasks"][0]] and list(tasks["task_index"]) == [0]

    # videos: every frame at i / fps, of the feature's size
    for base in cams:
        path = out / f"videos/{lr.rgb_key(base)}/chunk-000/file-000.mp4"
        with av.open(str(path)) as c:
            stream = c.streams.video[0]
            times = [f.time for f in c.decode(stream)]
            assert (stream.width, stream.height) == (SIZE, SIZE)
            assert stream.codec_context.name in ("libdav1d", "av1", "libaom-av1", "h264")
        assert times == pytest.approx([i / FPS for i in range(n)], abs=1e-6)


def test_statistics_are_lerobots(exported: tuple[Path, Path]) -> None:
    dataset, out = exported
    ds = Store(dataset)
    stats = json.loads((out / lr.STATS).read_text())
    action = ds.read("data/action").astype(np.float64)
    a = stats["action"]
    assert np.allclose(a["mean"], action.mean(0)) and np.allclose(a["std"], action.std(0))
    assert np.array_equal(a["min"], action.min(0)) and np.array_equal(a["max"], action.max(0))
    assert a["count"] == [len(action)]
    for q in st.QUANTILE_KEYS:  # count-weighted episode quantiles: inside the range
        assert np.all(np.asarray(a[q]) >= action.min(0) - 1e-9)
        assert np.all(np.asarray(a[q]) <= action.max(0) + 1e-9)
    cam = ds.attrs["cameras"][0]
    rgb = stats[lr.rgb_key(schema.camera_base(cam))]
    assert np.asarray(rgb["mean"]).shape == (3, 1, 1) and rgb["count"] == [DEMOS * FRAMES]
    frames = Store(ds.input_path("imported")).read(f"data/{cam}").astype(np.float64) / 255
    assert np.allclose(np.asarray(rgb["mean"]).ravel(), frames.mean(axis=(0, 1, 2)))
    depth = stats[lr.depth_key(schema.camera_base(cam))]
    z = ds.read(f"data/{schema.spatial_semantic_key(cam)}")[:, 1].astype(np.float64)
    assert np.asarray(depth["max"]).ravel()[0] == z.max()  # depth is not scaled by 255
    # one episode's quantiles from the histogram rule, on values whose answer is known
    s = st.numeric_stats(np.arange(1001, dtype=np.float32))
    assert s["q50"][0] == pytest.approx(500, abs=0.2) and s["q01"][0] == pytest.approx(10, abs=0.2)
    assert st.sample_indices(50) == list(range(50)) and len(st.sample_indices(20000)) == 1681


def test_round_trip_through_import(exported: tuple[Path, Path], tmp_path: Path) -> None:
    dataset, out = exported
    ds = Store(dataset)
    src = Store(ds.input_path("imported"))
    cfg = LerobotSourceConfig("lerobot", str(out))
    report = import_source(cfg, tmp_path / "back.zarr")  # the import@ stage's dispatch
    assert report.frames == ds.n_frames
    back = Store(tmp_path / "back.zarr", "imported")
    assert np.array_equal(back.episode_ends, ds.episode_ends)
    assert back.meta_strings(schema.EPISODE_INSTRUCTION) == ds.meta_strings(
        schema.EPISODE_INSTRUCTION
    )
    assert back.attrs["source"]["fps"] == FPS
    assert np.array_equal(back.read("data/action"), ds.read("data/action"))
    lowdim = [k for k in ds.attrs["lowdim"] if k != "action"]
    state = np.concatenate([ds.read(f"data/{k}").reshape(ds.n_frames, -1) for k in lowdim], 1)
    assert np.array_equal(back.read("data/observation.state"), state)
    for cam in ds.attrs["cameras"]:
        base = schema.camera_base(cam)
        z = ds.read(f"data/{schema.spatial_semantic_key(cam)}")
        mask = back.read(f"data/{lr.mask_key(base)}")
        depth = back.read(f"data/{lr.depth_key(base)}")
        assert mask.dtype == np.uint8 and depth.dtype == np.float32
        # exact: the [0, 1] value a reader gets rounds to the dataset's float16
        assert np.array_equal((mask / np.float32(255)).astype(np.float16), z[:, 0])
        assert np.array_equal(depth.astype(np.float16), z[:, 1])
        psnr = _psnr(back.read(f"data/{lr.rgb_key(base)}"), src.read(f"data/{cam}"))
        assert psnr >= MIN_PSNR, f"{cam}: {psnr:.1f} dB"
    assert back.cameras() == [lr.rgb_key(schema.camera_base(c)) for c in ds.attrs["cameras"]]


def _s2(*argv: str | Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "pipeline.cli", *map(str, argv)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_refusals_are_one_line(exported: tuple[Path, Path], tmp_path: Path) -> None:
    dataset, out = exported
    r = _s2("export", dataset, "--to", "lerobot", tmp_path / "x")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("s2: error: ")
    assert "no fixed frame rate" in r.stderr and "--fps" in r.stderr
    assert not (tmp_path / "x").exists()
    r = _s2("export", dataset, "--to", "lerobot", out, "--fps", "10")
    assert r.returncode == 2 and "already exists" in r.stderr
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    r = _s2("export", dataset, "--to", "lerobot", foreign, "--fps", "10", "--force")
    assert r.returncode == 2 and "--force replaces only a LeRobot dataset" in r.stderr
    assert (foreign / "notes.txt").read_text() == "keep me"
    with pytest.raises(StoreError, match="not a rate"):
        export_lerobot(dataset, tmp_path / "y", fps=float("inf"))
    imported = Store(dataset).input_path("imported")
    with pytest.raises(StoreError, match="expected a 'dataset' store"):
        export_lerobot(imported, tmp_path / "z", fps=10)
    r = _s2("import", "lerobot", dataset, tmp_path / "b.zarr")
    assert r.returncode == 2 and "not a LeRobot v3 dataset" in r.stderr
    r = _s2("export", dataset, "--to", "lerobot", out, "--fps", "10", "--force")
    assert r.returncode == 0, r.stderr  # our own export is replaced
    assert json.loads((out / lr.INFO).read_text())["fps"] == 10
    export_lerobot(dataset, out, True, fps=FPS)  # as the other tests expect it


@pytest.mark.slow
def test_lerobot_dataset_through_the_pipeline_and_out_again(tiny: Path, tmp_path: Path) -> None:
    """A dataset lerobot wrote -> import -> depth and masks (tiny models) -> assembled dataset
    -> export, its fps taken from the LeRobot source (no --fps), lerobot's keys kept."""
    sample = Path(__file__).resolve().parents[1] / "data" / "lerobot_written"
    params = parse_params(
        {
            "sources": {"push": {"kind": "lerobot", "path": str(sample)}},
            "variants": {"v": {"source": "push", "prompt": "block."}},
            "models": {"dir": str(tiny)},
            "ray": {"enabled": False},
            "segment": {"box_threshold": 0.0, "batch_size": 2},
            "depth": {"batch_size": 2},
        }
    )
    imported = tmp_path / "push.zarr"
    import_source(params.sources["push"], imported)
    paths = [tmp_path / n for n in ("depth.zarr", "mask.zarr", "ds.zarr")]
    build_variant(params, "v", imported, *paths, executor=LocalExecutor())
    report = export_lerobot(paths[2], tmp_path / "out")
    assert report.fps == 10 and report.frames == 12
    info = json.loads((tmp_path / "out" / lr.INFO).read_text())
    keys = ["observation.images.front", "observation.images.front_mask", "observation.image"]
    assert set(keys) <= set(info["features"])  # fmt: skip
    back = import_source(LerobotSourceConfig("lerobot", str(tmp_path / "out")), tmp_path / "b.zarr")
    assert back.frames == 12
    z = Store(paths[2]).read("data/observation.images.front_spatial_semantic")
    depth = Store(tmp_path / "b.zarr").read("data/observation.images.front_depth")
    assert np.array_equal(depth.astype(np.float16), z[:, 1])
