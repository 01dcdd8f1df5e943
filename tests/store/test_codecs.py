"""Storage choices: every codec round-trips, stores open with plain zarr, lossy only for frames."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from s2_zarr_codecs import H264, JpegXL

from pipeline import schema
from pipeline.config import Hdf5SourceConfig, StorageConfig, parse_section
from pipeline.errors import ConfigError
from pipeline.samples.camera import realistic_episode
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources import import_source
from pipeline.store import Store, StoreWriter, write_parts
from pipeline.store import codecs as storage

CODECS = ("lz4", "zstd", "jpegxl", "delta-zstd", "h264-lossless", "auto", "h264")
LOSSY = {"h264": 40.0}  # codec -> the PSNR (dB) it keeps on camera-like frames, as documented


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    """Two episodes (21 and 13 frames) of camera-like 128x128 frames: textured, sigma-2 noise
    (the sample's size: at 64x64 H.264 at crf 14 keeps 39.7 dB, under its stated 40)."""
    return [
        np.stack([c["robot0_agentview_left"] for _, c in realistic_episode("rice", n, i, 128)])
        for i, n in enumerate((21, 13))
    ]


def _write(path: Path, episodes: list[np.ndarray], images: str, kind: str = "imported") -> None:
    with StoreWriter(path, kind, storage=StorageConfig(images=images)) as w:  # type: ignore[arg-type]
        for i, ep in enumerate(episodes):
            actions = np.full((len(ep), 3), i + 0.125, np.float32)
            w.write_episode({"cam_image": ep, "action": actions})
        w.commit(schema.provenance(params={}, source={}))


@pytest.mark.parametrize("images", CODECS)
def test_every_codec_round_trips(tmp_path: Path, frames: list[np.ndarray], images: str) -> None:
    out = tmp_path / f"{images}.zarr"
    _write(out, frames, images)
    store = Store(out)
    got = np.asarray(store.array("cam_image")[:])
    want = np.concatenate(frames)
    if images in LOSSY:
        assert psnr(got, want) >= LOSSY[images]
        assert not np.array_equal(got, want)  # really lossy: the test would catch a no-op
    else:
        np.testing.assert_array_equal(got, want)
    # Windows across chunk and episode edges read the same frames as the whole array.
    np.testing.assert_array_equal(np.asarray(store.array("cam_image")[15:33]), got[15:33])
    np.testing.assert_array_equal(store.array("action")[:, 0], [0.125] * 21 + [1.125] * 13)
    record = store.attrs[schema.ATTR_STORAGE]
    cam = dict(record["data/cam_image"])
    if images == "auto":  # chose one of the candidates (tests/store/test_auto_codec.py)
        assert cam.pop("auto")["chosen"] == f"{cam['codec']}@{cam['chunk_rows']}"
        images = cam["codec"]
    chunk = {"jpegxl": 1, "delta-zstd": 32}.get(images, 16)  # JPEG-XL: one frame a chunk
    assert cam == {"codec": images, "lossy": images in LOSSY, "chunk_rows": chunk}
    assert record["data/action"]["codec"] == "lz4" and not record["data/action"]["lossy"]


def test_writer_bytes_are_what_zarr_itself_writes(tmp_path: Path, frames: list[np.ndarray]) -> None:
    """The writer builds shards itself; zarr writing the same frames with the same metadata
    must decode to the very same values (x264 and libjxl are deterministic)."""
    want = np.concatenate(frames)
    for images, codec in (("h264", H264(crf=14)), ("jpegxl", JpegXL())):
        ours = tmp_path / f"ours-{images}.zarr"
        _write(ours, frames, images)
        theirs = zarr.create_array(
            tmp_path / f"zarr-{images}.zarr",
            shape=want.shape,
            dtype=np.uint8,
            chunks=Store(ours).array("cam_image").chunks,
            shards=Store(ours).array("cam_image").shards,
            serializer=codec,
            compressors=None,
            fill_value=0,
        )
        theirs[:] = want
        np.testing.assert_array_equal(Store(ours).array("cam_image")[:], theirs[:])
        chunk = want[:16]
        assert codec.encode_frames(chunk) == codec.encode_frames(chunk.copy())  # deterministic


@pytest.mark.slow
def test_stores_open_with_plain_zarr_without_s2_pipeline(
    tmp_path: Path, frames: list[np.ndarray]
) -> None:
    """What the README says: zarr and s2-zarr-codecs (its entry points) read every choice, in a
    process that never imports s2-pipeline. A codec added to s2-zarr-codecs after it was
    installed has no entry point until it is installed again (`uv pip install -e
    ./s2-zarr-codecs`): such codecs are left out here, with a warning."""
    from importlib.metadata import entry_points

    installed = {ep.name for ep in entry_points(group="zarr.codecs")}
    if "s2_delta_zstd" not in installed:
        import warnings

        warnings.warn(
            "s2-zarr-codecs is installed without the s2_delta_zstd entry point: install it again",
            stacklevel=1,
        )
    codecs = [c for c in CODECS if "s2_delta_zstd" in installed or c not in ("delta-zstd", "auto")]
    for images in codecs:
        _write(tmp_path / f"{images}.zarr", frames, images)
    code = (
        "import json, sys, zarr\n"
        "out = {}\n"
        "for path in sys.argv[1:]:\n"
        "    g = zarr.open_group(path, mode='r')\n"
        "    a = g['data/cam_image'][:]\n"
        "    out[path] = [list(a.shape), int(a.astype('int64').sum())]\n"
        "assert not [m for m in sys.modules if m == 'pipeline' or m.startswith('pipeline.')]\n"
        "print(json.dumps(out))\n"
    )
    paths = [str(tmp_path / f"{c}.zarr") for c in codecs]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run(
        [sys.executable, "-c", code, *paths],
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
        env=env,
    )
    got = json.loads(res.stdout)
    want = np.concatenate(frames)
    for images, path in zip(codecs, paths, strict=True):
        shape, total = got[path]
        assert shape == list(want.shape)
        if images not in LOSSY:
            assert total == int(want.astype(np.int64).sum())


@pytest.mark.parametrize("images", CODECS)
def test_masks_depth_actions_never_lossy(
    tmp_path: Path, frames: list[np.ndarray], images: str
) -> None:
    """Whatever `storage.images` says, only an imported store's camera frames may be lossy."""
    cfg = StorageConfig(images=images)  # type: ignore[arg-type]
    rgb = frames[0]
    gray = rgb[..., 0]
    depth = (gray / 255).astype(np.float16)
    stores = {
        "imported": {
            "cam_image": rgb,
            "cam_depth": rgb,  # a depth map that happens to be uint8 (H, W, 3)
            "cam_segmentation_instance": rgb,
            "action": np.zeros((len(rgb), 2), np.float32),
        },
        "depth": {"cam_depth": depth, "other": rgb},
        "mask": {"cam_mask": gray, "cam_mask_per_class": rgb[:, None, ..., 0], "rgb_like": rgb},
        "dataset": {
            "cam_spatial_semantic": np.stack([depth, depth], 1),
            "cam_image": rgb,
            "action": np.zeros((len(rgb), 2), np.float32),
        },
    }
    for kind, arrays in stores.items():
        out = tmp_path / f"{kind}.zarr"
        with StoreWriter(out, kind, storage=cfg) as w:
            w.write_episode(arrays)
            w.commit(schema.provenance(params={}, source={}, cameras=["cam_image"]))
        g = zarr.open_group(out, mode="r")
        record = g.attrs[schema.ATTR_STORAGE]
        for name, values in arrays.items():
            key = f"data/{name}"
            lossy_allowed = kind == "imported" and name == "cam_image"
            assert record[key]["lossy"] == (lossy_allowed and images in LOSSY), (kind, name)
            if not (lossy_allowed and images in LOSSY):
                np.testing.assert_array_equal(g[key][:], values)
                meta = json.dumps(g[key].metadata.to_dict()["codecs"])
                assert lossy_allowed or "s2_h264" not in meta
    # And in the one place that decides, for any name, kind and row shape:
    for kind in schema.KINDS:
        for name in ("data/action", "data/x_depth", "data/x_mask", "data/x_spatial_semantic"):
            for shape, dtype in (((8, 8, 3), np.uint8), ((8, 8), np.uint8), ((2, 8, 8), "f2")):
                codec = storage.codec_for(kind, name, shape, np.dtype(dtype), cfg)
                assert not codec.lossy


def test_hdf5_import_records_its_storage(tmp_path: Path) -> None:
    src = write_sample_hdf5(tmp_path / "s.hdf5", demos=2, frames=20)
    cfg = parse_section(
        Hdf5SourceConfig,
        {"kind": "hdf5", "path": str(src), "storage": {"images": "h264", "crf": 10}},
        "test",
    )
    import_source(cfg, tmp_path / "s.zarr")
    store = Store(tmp_path / "s.zarr")
    assert store.attrs["params"]["storage"] == {"images": "h264", "crf": 10, "chunk_frames": None}
    cams = store.cameras()
    assert cams and all(store.attrs["storage"][f"data/{c}"]["lossy"] for c in cams)
    meta = store.array(cams[0]).metadata.to_dict()["codecs"][0]["configuration"]["codecs"][0]
    assert meta == {
        "name": "s2_h264",
        "configuration": {"crf": 10, "preset": "veryfast", "tune": "film"},
    }
    assert not store.attrs["storage"]["data/robot0_eef_pos"]["lossy"]


def test_storage_params_are_checked() -> None:
    def parse(storage: object) -> object:
        return parse_section(
            Hdf5SourceConfig, {"kind": "hdf5", "path": "x", "storage": storage}, "params.yaml"
        )

    with pytest.raises(
        ConfigError, match=r"storage.images is 'av1'; allowed: 'auto', 'lz4', 'zstd'"
    ):
        parse({"images": "av1"})
    with pytest.raises(ConfigError, match=r"storage.crf is 52; it must be between 0 and 51"):
        parse({"images": "h264", "crf": 52})
    with pytest.raises(ConfigError, match=r"unknown key storage.quality"):
        parse({"quality": 90})
    assert parse(None).storage == StorageConfig()  # type: ignore[attr-defined]


def test_layout_and_codec_chunking() -> None:
    small = storage.layout(
        storage.codec_for("imported", "c", (128, 128, 3), np.dtype("u1"), StorageConfig("lz4")),
        (128, 128, 3),
        np.dtype("u1"),
    )
    assert small.chunk_rows == 16 and small.shard_rows % 16 == 0
    jxl = storage.codec_for("imported", "c", (128, 128, 3), np.dtype("u1"), StorageConfig("jpegxl"))
    assert (
        jxl.name == "jpegxl" and storage.layout(jxl, (128, 128, 3), np.dtype("u1")).chunk_rows == 1
    )
    wide = schema.layout_for((480, 640, 3), np.dtype(np.uint8))
    assert wide.chunk_rows == 1  # a frame of more than CHUNK_BYTES / 2 is its own chunk
    h264 = storage.codec_for("imported", "c", (480, 640, 3), np.dtype("u1"), StorageConfig("h264"))
    assert storage.layout(h264, (480, 640, 3), np.dtype("u1")).chunk_rows == 16  # one GOP
    forced = StorageConfig("lz4", chunk_frames=5)
    lz4 = storage.codec_for("imported", "c", (480, 640, 3), np.dtype("u1"), forced)
    assert storage.layout(lz4, (480, 640, 3), np.dtype("u1")).chunk_rows == 5


def test_write_parts_many_buffers(tmp_path: Path) -> None:
    """More parts than one writev takes, and empty ones: the file is their concatenation."""
    rng = np.random.default_rng(0)
    parts = [rng.bytes(int(n)) for n in rng.integers(0, 50, 3000)]
    write_parts(tmp_path / "f", parts)
    assert (tmp_path / "f").read_bytes() == b"".join(parts)


@pytest.mark.slow
def test_lossless_jpegxl_is_lossless_where_libjxls_fast_path_is_not() -> None:
    """libjxl's lossless effort 1 changes a pixel of some frames (found with imagecodecs
    2026.3.6 on small noisy frames): the codec checks and encodes those again."""
    import imagecodecs
    from s2_zarr_codecs import JpegXL

    rng = np.random.default_rng(6)
    frames = [
        rng.integers(0, 256, (*rng.integers(1, 41, 2), 3), dtype=np.uint8) for _ in range(800)
    ]
    fast = [
        np.asarray(imagecodecs.jpegxl_decode(imagecodecs.jpegxl_encode(f, lossless=True, effort=1)))
        for f in frames
    ]
    assert any(not np.array_equal(d.reshape(f.shape), f) for d, f in zip(fast, frames, strict=True))
    codec = JpegXL()
    for f in frames:
        assert np.array_equal(
            codec.decode_frames(codec.encode_frames(f[None]), (1, *f.shape)), f[None]
        )
