"""`kind: lerobot` on a dataset lerobot itself wrote (tests/data/lerobot_written, made by
`scripts/lerobot_check.py sample` with lerobot 0.4.4's create / add_frame / save_episode):
episodes in order, the video decoded at its timestamps, the image feature, state and actions
exactly as lerobot was given them, tasks as instructions, through params.yaml's section."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline import schema
from pipeline.config import parse_params
from pipeline.errors import SourceError
from pipeline.sources import import_source
from pipeline.store import Store
from scripts.lerobot_check import SAMPLE_LENGTHS, SAMPLE_TASKS, sample_frames
from tests.conftest import REPO

SAMPLE = REPO / "tests" / "data" / "lerobot_written"
MIN_PSNR = 34.0  # dB: lerobot's AV1 (crf 30) of the 32 px gradients: 38.1 at worst, measured


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 10 * np.log10(255**2 / mse)


def test_lerobot_written_dataset_imports(tmp_path: Path) -> None:
    params = parse_params({"sources": {"push": {"kind": "lerobot", "path": str(SAMPLE)}}})
    report = import_source(params.sources["push"], tmp_path / "push.zarr")
    assert (report.episodes, report.frames) == (2, sum(SAMPLE_LENGTHS))
    store = Store(tmp_path / "push.zarr", "imported")
    assert list(store.episode_ends) == list(np.cumsum(SAMPLE_LENGTHS))
    assert store.meta_strings(schema.EPISODE_INSTRUCTION) == list(SAMPLE_TASKS)
    assert store.episode_names == ["episode_000000", "episode_000001"]
    assert store.cameras() == ["observation.images.front", "observation.image"]
    source = store.attrs["source"]
    assert source["kind"] == "lerobot" and source["fps"] == 10
    assert source["codebase_version"] == "v3.0" and len(source["sha256"]) == 64
    for i, n in enumerate(SAMPLE_LENGTHS):
        want = sample_frames(i, n)
        got = store.episode(i, list(want))
        for key in ("observation.state", "action", "observation.image"):  # lossless
            assert np.array_equal(got[key], want[key]), key
        video = got["observation.images.front"]
        assert video.shape == (n, 32, 32, 3)
        psnr = _psnr(video, want["observation.images.front"])
        assert psnr >= MIN_PSNR, f"episode {i}: {psnr:.1f} dB"
        # each frame is its own time's frame, not a neighbour's
        for k in range(1, n):
            assert _psnr(video[k], want["observation.images.front"][k]) > _psnr(
                video[k], want["observation.images.front"][k - 1]
            )


def test_camera_selection_and_refusal(tmp_path: Path) -> None:
    params = parse_params(
        {
            "sources": {
                "p": {"kind": "lerobot", "path": str(SAMPLE), "cameras": ["observation.image"]}
            }
        }
    )
    import_source(params.sources["p"], tmp_path / "one.zarr")
    assert Store(tmp_path / "one.zarr").cameras() == ["observation.image"]
    bad = parse_params(
        {"sources": {"p": {"kind": "lerobot", "path": str(SAMPLE), "cameras": ["wrist"]}}}
    )
    with pytest.raises(SourceError, match="has no RGB video or image feature 'wrist'"):
        import_source(bad.sources["p"], tmp_path / "two.zarr")
    assert not (tmp_path / "two.zarr").exists()


def test_sample_is_what_lerobot_wrote() -> None:
    info = json.loads((SAMPLE / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == sum(SAMPLE_LENGTHS)
