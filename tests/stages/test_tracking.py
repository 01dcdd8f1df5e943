"""segment@ with `segment.mode: track`: the frame mode's store layout, whole episodes a work
item, provenance, the per-episode cache key, and config errors (tiny models, no Ray)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from pipeline import schema
from pipeline.config import ModelsConfig, SegmentConfig, parse_params, segment_stage
from pipeline.errors import ConfigError
from pipeline.execution import LocalExecutor
from pipeline.features import tracking
from pipeline.features.channels import stored_mask
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.tracking import track
from pipeline.prompt import Prompt
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.segment import build_masks, segment_key
from pipeline.store import Store
from tests.conftest import REPO, hdf5_source

CAM = "robot0_eye_in_hand_image"
PROMPT = "rice. bowl."
SEGMENT = {"box_threshold": 0.0, "max_detections": 3, "batch_size": 2}


def params(tiny: Path, cache: Path | None = None, **segment: object) -> object:
    return parse_params(
        {
            "models": {"dir": str(tiny)},
            "sources": {"rice": {"kind": "hdf5", "path": "x.hdf5"}},
            "variants": {"rice": {"source": "rice", "prompt": PROMPT}},
            "segment": {**SEGMENT, **segment},
            # Items of 2 frames in frame mode; track mode must take whole episodes anyway.
            "ray": {"enabled": False, "frames_per_task": 2, "threads_per_actor": 1},
            "cache": {"enabled": cache is not None, "dir": str(cache or "unused")},
        }
    )


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("track")
    write_sample_hdf5(
        root / "rice.hdf5",
        instance="rice",
        demos=2,
        seed=5,
        frames=7,
        cameras=["robot0_eye_in_hand"],
        size=48,
    )
    import_hdf5(hdf5_source(root / "rice.hdf5"), root / "rice.zarr")
    return root / "rice.zarr"


@pytest.fixture(scope="module")
def stores(imported: Path, tiny: Path) -> dict[str, Path]:
    out = {}
    for mode in ("frame", "track"):
        p = params(tiny, mode=mode, redetect_every=3)
        out[mode] = imported.parent / f"{mode}.zarr"
        build_masks(segment_stage(p, "rice"), imported, out[mode], executor=LocalExecutor())  # type: ignore[arg-type]
    return out


def layout(path: Path) -> dict[str, object]:
    """What a reader sees of a store besides its values: arrays, shapes, dtypes, codecs,
    chunks and the root attributes' names."""
    store = Store(path, "mask")
    arrays = {}
    for key in store.data_keys():
        meta = json.loads((path / "data" / key / "zarr.json").read_text())
        meta.pop("attributes", None)
        arrays[key] = meta
    return {"arrays": arrays, "attrs": sorted(store.attrs), "storage": store.attrs["storage"]}


@pytest.mark.slow
def test_a_track_store_has_the_frame_stores_layout(stores: dict[str, Path]) -> None:
    assert layout(stores["track"]) == layout(stores["frame"])
    frame, track = Store(stores["frame"], "mask"), Store(stores["track"], "mask")
    assert track.episode_names == frame.episode_names
    assert frame.attrs["params"]["segment"]["mode"] == "frame"
    assert track.attrs["params"]["segment"]["mode"] == "track"
    assert track.attrs["params"]["segment"]["redetect_every"] == 3
    assert set(track.attrs["frames_without_detection"]) == {CAM}


@pytest.mark.slow
def test_track_mode_follows_each_episode_whole(
    imported: Path, tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`ray.frames_per_task` is 2, yet each episode is tracked from its first frame to its
    last (detections on frames 0 and 5 only, not at each 2-frame item's start): the store
    equals the encoder's tracking of each whole episode."""
    monkeypatch.setattr(tracking, "REDETECT_AREA_FRACTION", 0.0)  # the cadence alone
    p = params(tiny, mode="track", redetect_every=5)
    out = tmp_path / "track.zarr"
    build_masks(segment_stage(p, "rice"), imported, out, executor=LocalExecutor())  # type: ignore[arg-type]
    src, got = Store(imported), Store(out, "mask")
    cfg = SegmentConfig(**SEGMENT, mode="track", redetect_every=5)  # type: ignore[arg-type]
    enc = SpatialSemanticEncoder(ModelsConfig(dir=str(tiny)), cfg, None)
    keys = schema.detection_keys(CAM)
    for i in range(src.n_episodes):
        sl = src.episode_slice(i)
        res = track(enc, src.array(CAM)[sl], PROMPT)
        assert res.detected == [0, 5]
        want_mask = stored_mask(res.masks.mask)
        np.testing.assert_array_equal(got.read(schema.mask_key(CAM))[sl], want_mask)
        for name in ("boxes", "scores", "labels", "count"):
            want = res.masks.counts if name == "count" else getattr(res.masks, name)
            np.testing.assert_array_equal(got.read(keys[name])[sl], want, err_msg=name)


@pytest.mark.slow
def test_the_cache_key_names_the_mode_and_the_cadence(
    imported: Path, tiny: Path, tmp_path: Path
) -> None:
    cache = tmp_path / "cache"

    def key(**segment: object) -> str:
        cfg = segment_stage(params(tiny, cache, **segment), "rice")  # type: ignore[arg-type]
        enc = SpatialSemanticEncoder(cfg.models, cfg.segment, None)
        k = segment_key(cfg, enc, Prompt.parse(PROMPT))
        assert k is not None
        return json.dumps(k.parts["params"], sort_keys=True)

    keys = {key(mode="frame"), key(mode="track"), key(mode="track", redetect_every=4)}
    assert len(keys) == 3

    def computed(mode: str) -> int:
        p = params(tiny, cache, mode=mode, redetect_every=3)
        out = tmp_path / f"{mode}.zarr"
        report = build_masks(segment_stage(p, "rice"), imported, out, force=True)  # type: ignore[arg-type]
        assert report.cached is not None
        return report.computed

    assert [computed("frame"), computed("track"), computed("track"), computed("frame")] == [
        2,
        2,
        0,
        0,
    ]


@pytest.mark.parametrize(
    ("segment", "message"),
    [
        ({"mode": "video"}, "segment.mode is 'video'; allowed: 'frame', 'track'"),
        ({"mode": 1}, "segment.mode is 1; allowed"),
        ({"redetect_every": 0}, "segment.redetect_every is 0; it must be between 1 and 100000"),
        ({"redetect_every": 10**6}, "segment.redetect_every is 1000000; it must be between"),
        ({"redetect_every": 2.5}, "segment.redetect_every must be int"),
    ],
)
def test_bad_modes_and_cadences_name_the_key(
    tiny: Path, segment: dict[str, object], message: str
) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        params(tiny, **segment)


@pytest.mark.slow  # a Ray cluster
def test_track_mode_on_ray_equals_the_local_store(
    imported: Path, tiny: Path, tmp_path: Path, ray_head: Any
) -> None:
    """`s2 segment --mode track` on Ray (2 actors, items of 2 frames asked for) writes the
    bytes a local run writes: each episode went whole to one actor."""
    (tmp_path / "params.yaml").write_text(
        yaml.safe_dump(
            {
                "models": {"dir": str(tiny)},
                "segment": SEGMENT,
                "ray": {"actors": 2, "threads_per_actor": 1, "frames_per_task": 2},
                "cache": {"enabled": False},
            }
        )
    )
    out = tmp_path / "ray.zarr"
    cmd = [sys.executable, "-m", "pipeline.cli", "segment", str(imported), str(out)]
    cmd += ["--params", str(tmp_path / "params.yaml"), "--prompt", PROMPT, "--name", "rice"]
    cmd += ["--mode", "track", "--redetect-every", "3"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "RAY_ADDRESS": ray_head.address}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    local = tmp_path / "local.zarr"
    subprocess.run([*cmd[:5], str(local), *cmd[6:], "--local"], env=env, check=True, timeout=900)
    got, want = Store(out, "mask"), Store(local, "mask")
    assert got.attrs["params"]["segment"]["mode"] == "track"
    for key in want.data_keys():
        np.testing.assert_array_equal(got.read(key), want.read(key), err_msg=key)
