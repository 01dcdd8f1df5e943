"""`storage.images: auto` and the time-chunked lossless codecs, on real robomimic frames.

The choice is measured on the source's own first frames, by bytes alone, so it must be the same
on every run; the new codecs (delta-zstd, h264-lossless) must decode to exactly the frames.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import zarr

from pipeline import schema
from pipeline.config import StorageConfig
from pipeline.store import Store, StoreWriter, codecs
from tests.conftest import REALDATA, needs_realdata

ROBOMIMIC = REALDATA / "hdf5" / "robomimic_lift_image84_from_robosuite_demo.hdf5"
CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")


@pytest.fixture(scope="module")
def real() -> dict[str, list[np.ndarray]]:
    """A small slice of the real robomimic Lift renders: 150 and 70 frames of two demos."""
    if not ROBOMIMIC.is_file():
        pytest.skip(f"{ROBOMIMIC} not present")
    with h5py.File(ROBOMIMIC, "r") as f:
        return {
            cam: [f[f"data/demo_1/obs/{cam}"][:150], f[f"data/demo_2/obs/{cam}"][:70]]
            for cam in CAMERAS
        }


def _write(path: Path, episodes: dict[str, list[np.ndarray]], storage: StorageConfig) -> Store:
    n_eps = len(next(iter(episodes.values())))
    with StoreWriter(path, "imported", storage=storage) as w:
        for i in range(n_eps):
            rows = {cam: eps[i] for cam, eps in episodes.items()}
            rows["action"] = np.full((len(episodes[CAMERAS[0]][i]), 2), i, np.float32)
            w.write_episode(rows)
        w.commit(schema.provenance(params={}, source={}))
    return Store(path)


@needs_realdata
@pytest.mark.parametrize("images", ["delta-zstd", "h264-lossless", "auto"])
def test_new_codecs_round_trip_real_frames_exactly(
    tmp_path: Path, real: dict[str, list[np.ndarray]], images: str
) -> None:
    store = _write(tmp_path / "s.zarr", real, StorageConfig(images=images))  # type: ignore[arg-type]
    for cam in CAMERAS:
        np.testing.assert_array_equal(store.array(cam)[:], np.concatenate(real[cam]))
        rec = store.attrs["storage"][f"data/{cam}"]
        assert rec["lossy"] is False
        if images != "auto":
            assert rec["codec"] == images and "auto" not in rec
    # Read back by plain zarr too (the codecs register themselves with zarr).
    g = zarr.open_group(tmp_path / "s.zarr", mode="r")
    np.testing.assert_array_equal(
        g[f"data/{CAMERAS[0]}"][140:156], np.concatenate(real[CAMERAS[0]])[140:156]
    )


@needs_realdata
def test_auto_choice_is_recorded_deterministic_and_the_smallest(
    tmp_path: Path, real: dict[str, list[np.ndarray]]
) -> None:
    a = _write(tmp_path / "a.zarr", real, StorageConfig())
    b = _write(tmp_path / "b.zarr", real, StorageConfig())
    assert a.attrs["storage"] == b.attrs["storage"]
    assert a.attrs["generation"] == b.attrs["generation"]
    for cam in CAMERAS:
        rec = a.attrs["storage"][f"data/{cam}"]
        auto = rec["auto"]
        sizes = auto["candidates"]
        assert list(sizes) == [f"{c}@{n}" for c, n in codecs.AUTO_CANDIDATES]
        assert auto["chosen"] == min(sizes, key=lambda k: sizes[k])  # the smallest here
        assert auto["chosen"] == f"{rec['codec']}@{rec['chunk_rows']}"
        assert auto["sample_frames"] == codecs.SAMPLE_FRAMES
        assert auto["sample_raw_bytes"] == codecs.SAMPLE_FRAMES * 84 * 84 * 3
        # Real renders share most of each frame with the one before: time wins, and by far.
        assert auto["chosen"] == "delta-zstd@32"
        assert sizes["delta-zstd@32"] < 0.6 * sizes["jpegxl@1"]
    # Same frames, same choice, same bytes on disk.
    for cam in CAMERAS:
        shard = Path(f"data/{cam}/c/0/0/0/0")
        assert (tmp_path / "a.zarr" / shard).read_bytes() == (
            tmp_path / "b.zarr" / shard
        ).read_bytes()


def _photos(n: int, sigma: float, seed: int = 0) -> np.ndarray:
    """`n` unrelated smooth 64x64 pictures with sensor noise `sigma`: photos, not a video."""
    rng = np.random.default_rng(seed)
    yy, xx = (g[..., None] for g in np.mgrid[0:64, 0:64] / 64.0)
    out = []
    for _ in range(n):
        c = rng.uniform(0, 255, (6, 3))
        wave = np.sin(6 * xx + c[4] / 40) * np.cos(5 * yy + c[5] / 40) / 2
        pic = (c[0] + c[1] * xx + c[2] * yy + c[3] * wave) / (1.5 + (c[1] + c[2]) / 255)
        out.append(np.clip(pic + rng.normal(0, sigma, pic.shape), 0, 255).astype(np.uint8))
    return np.stack(out)


def test_auto_picks_jpegxl_where_frames_share_nothing(tmp_path: Path) -> None:
    """Unrelated photos (the ROS1 bags' single camera shots are like this): nothing to gain
    from time. JPEG-XL reads slowly (codecs.SLOW_READ), so it is chosen only where it saves a
    third of the bytes: on clean photos it does, on noisier ones zstd is kept."""
    frames = _photos(40, sigma=0.5)
    store = _write(tmp_path / "n.zarr", {CAMERAS[0]: [frames]}, StorageConfig())
    rec = store.attrs["storage"][f"data/{CAMERAS[0]}"]
    assert (rec["codec"], rec["chunk_rows"], rec["auto"]["chosen"]) == ("jpegxl", 1, "jpegxl@1")
    sizes = rec["auto"]["candidates"]
    best_other = min(v for k, v in sizes.items() if k != "jpegxl@1")
    assert sizes["jpegxl@1"] <= codecs.SLOW_READ_SAVING * best_other
    assert rec["auto"]["sample_frames"] == 40  # shorter than the sample: all of it
    assert rec["auto"]["slow_read"] == ["jpegxl@1"]
    np.testing.assert_array_equal(store.array(CAMERAS[0])[:], frames)
    # Noisier photos: JPEG-XL is still the smallest, but saves less than a third: zstd.
    noisy = codecs.choose("imported", "data/cam_image", _photos(40, sigma=2.0)).auto
    assert noisy is not None
    sizes = noisy["candidates"]
    assert min(sizes, key=lambda k: sizes[k]) == "jpegxl@1"
    assert noisy["chosen"] == "zstd@16"


@needs_realdata
def test_a_codec_named_in_params_wins(tmp_path: Path, real: dict[str, list[np.ndarray]]) -> None:
    store = _write(tmp_path / "j.zarr", real, StorageConfig(images="jpegxl"))
    for cam in CAMERAS:
        assert store.attrs["storage"][f"data/{cam}"] == {
            "codec": "jpegxl",
            "lossy": False,
            "chunk_rows": 1,
        }
    # chunk_frames with auto: every candidate is measured at that chunking.
    store = _write(tmp_path / "c.zarr", real, StorageConfig(chunk_frames=8))
    auto = store.attrs["storage"][f"data/{CAMERAS[0]}"]["auto"]
    assert set(auto["candidates"]) == {"jpegxl@8", "zstd@8", "delta-zstd@8"}


def test_auto_decides_mid_episode_and_replays_exactly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The sample span ends inside a `fill` (the HDF5 importer's read_direct path) and after
    episode ends: the rows kept and the rest land in order, with the same per-episode digests
    as a store written with the chosen codec named."""
    monkeypatch.setattr(codecs, "SPAN_FRAMES", 37)
    rng = np.random.default_rng(3)
    base = rng.integers(0, 255, (1, 24, 24, 3), dtype=np.uint8)
    eps = [
        np.repeat(base, n, axis=0) + np.arange(n, dtype=np.uint8)[:, None, None, None]
        for n in (20, 9, 50)
    ]

    def write(path: Path, storage: StorageConfig) -> Store:
        with StoreWriter(path, "imported", storage=storage) as w:
            w.add_array("cam_image", eps[0].shape[1:], np.uint8)
            w.add_array("action", (2,), np.float32)
            for ep in eps:

                def read_into(dest: np.ndarray, a: int, b: int, ep: np.ndarray = ep) -> None:
                    dest[...] = ep[a:b]

                w.fill("cam_image", len(ep), read_into)
                w.append("action", np.zeros((len(ep), 2), np.float32))
                w.end_episode()
            w.commit(schema.provenance(params={}, source={}))
        return Store(path)

    auto = write(tmp_path / "auto.zarr", StorageConfig())
    np.testing.assert_array_equal(auto.array("cam_image")[:], np.concatenate(eps))
    np.testing.assert_array_equal(auto.episode_ends, [20, 29, 79])
    rec = auto.attrs["storage"]["data/cam_image"]
    assert rec["auto"]["sample_frames"] == 37  # the span: every frame kept before choosing
    fixed = write(
        tmp_path / "fixed.zarr", StorageConfig(images=rec["codec"], chunk_frames=rec["chunk_rows"])
    )
    digests = f"{schema.FRAMES_DIGEST_PREFIX}cam_image"
    assert auto.meta_strings(digests) == fixed.meta_strings(digests)
    assert len(auto.meta_strings(digests)) == 3


@needs_realdata
@pytest.mark.slow
def test_inspect_shows_the_choice(tmp_path: Path, real: dict[str, list[np.ndarray]]) -> None:
    _write(tmp_path / "s.zarr", real, StorageConfig())
    out = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "inspect", str(tmp_path / "s.zarr")],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    line = next(
        ln for ln in out.splitlines() if ln.strip().startswith(f"storage data/{CAMERAS[0]}:")
    )
    assert "delta-zstd, 32 frames a chunk, lossless; auto chose delta-zstd@32 on 64 sample" in line
    assert "jpegxl@1 0." in line
