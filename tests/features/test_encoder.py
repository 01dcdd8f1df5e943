"""pipeline.features and the models CLI, on tiny random models."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline import schema
from pipeline.cli import main
from pipeline.config import DepthConfig, ModelsConfig, SegmentConfig
from pipeline.features.channels import normalize_depth
from pipeline.features.encoder import SpatialSemanticEncoder, fuse_masks
from pipeline.store import StoreWriter
from tests.agreement import assert_depth_agrees, assert_detections_agree, assert_masks_agree

PROMPT = "Rice. Bowl"


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    rng = np.random.default_rng(3)
    f = rng.integers(0, 256, (5, 40, 56, 3), dtype=np.uint8)
    f[:, 8:24, 10:30] = (30, 200, 90)
    return f


def encoder(tiny: Path, **segment: object) -> SpatialSemanticEncoder:
    seg = dataclasses.replace(SegmentConfig(box_threshold=0.0), **segment)  # type: ignore[arg-type]
    return SpatialSemanticEncoder(ModelsConfig(dir=str(tiny)), seg, DepthConfig(batch_size=2))


@pytest.fixture(scope="module")
def enc(tiny: Path) -> SpatialSemanticEncoder:
    return encoder(tiny, per_class=True, max_detections=6, batch_size=2)


def test_z_is_two_channels_in_unit_range(enc: SpatialSemanticEncoder, frames: np.ndarray) -> None:
    z = enc(frames, PROMPT)
    assert z.shape == (5, 2, 40, 56) and z.dtype == np.float32
    assert z.min() >= 0 and z.max() <= 1
    np.testing.assert_array_equal(z[:, 0], enc.masks(frames, PROMPT).mask)
    np.testing.assert_array_equal(z[:, 1], enc.depth(frames))
    assert enc(frames[0], PROMPT).shape == (1, 2, 40, 56)  # one (H, W, 3) frame


@pytest.mark.slow
def test_results_agree_across_batch_sizes(tiny: Path, frames: np.ndarray) -> None:
    """A frame batched with other frames may differ in the last bits (torch's kernels block by
    batch shape): within the stated tolerance (tests/agreement.py), not bit for bit."""
    results = []
    for bs in (1, 2, 8):
        e = encoder(tiny, batch_size=bs, max_detections=4)
        e.depth_config = DepthConfig(batch_size=bs)
        results.append((e.masks(frames, PROMPT), e.depth(frames)))
    (m0, d0), rest = results[0], results[1:]
    assert m0.counts.all() and d0.any()  # boxes found, depth varies: the comparison means something
    for m, d in rest:
        assert_detections_agree(
            {"count": m.counts, "labels": m.labels, "boxes": m.boxes, "scores": m.scores},
            {"count": m0.counts, "labels": m0.labels, "boxes": m0.boxes, "scores": m0.scores},
        )
        assert_masks_agree(m.mask, m0.mask)
        assert_depth_agrees(d, d0)


@pytest.mark.parametrize("mode", ["binary", "prob"])
def test_fused_mask_is_max_of_box_masks(tiny: Path, frames: np.ndarray, mode: str) -> None:
    e = encoder(tiny, fuse_mode=mode, per_class=True, max_detections=5, text_threshold=0.5)
    r = e.masks(frames, PROMPT, keep_box_masks=True)
    assert r.box_masks is not None and r.per_class is not None
    assert r.classes == ["rice", "bowl"] and r.per_class.shape == (5, 2, 40, 56)
    assert r.counts.tolist() == [5] * 5
    for i, masks in enumerate(r.box_masks):
        assert masks.shape == (5, 40, 56)
        np.testing.assert_array_equal(r.mask[i], masks.max(axis=0))
        if mode == "binary":
            assert set(np.unique(masks)) <= {0.0, 1.0}
        else:
            assert 0 < masks.mean() < 1
        labels = r.labels[i, : r.counts[i]]
        for c in range(2):
            want = masks[labels == c].max(axis=0) if (labels == c).any() else 0 * r.mask[i]
            np.testing.assert_array_equal(r.per_class[i, c], want)


def test_fuse_masks_of_nothing_is_zero() -> None:
    import torch

    assert fuse_masks(torch.zeros(0, 3, 4), (3, 4)).eq(0).all()


def test_no_detection_gives_zero_mask(tiny: Path, frames: np.ndarray) -> None:
    r = encoder(tiny, box_threshold=1.0, per_class=True, max_detections=4).masks(frames, PROMPT)
    assert r.mask.shape == (5, 40, 56) and not r.mask.any()
    assert r.per_class is not None and not r.per_class.any()
    assert r.counts.tolist() == [0] * 5 and r.frames_without_detection == 5
    assert (r.labels == -1).all() and not r.boxes.any() and not r.scores.any()
    assert r.boxes.shape == (5, 4, 4) and all(len(r.detections(i)) == 0 for i in range(5))


def test_detections_padded_to_k(enc: SpatialSemanticEncoder, frames: np.ndarray) -> None:
    r = enc.masks(frames, PROMPT)
    assert r.boxes.shape == (5, 6, 4) and r.scores.shape == (5, 6) and r.labels.shape == (5, 6)
    for i in range(5):
        n = int(r.counts[i])
        assert (np.diff(r.scores[i, :n]) <= 0).all()  # best first
        assert ((r.labels[i, :n] >= -1) & (r.labels[i, :n] < 2)).all()
        assert (r.labels[i, n:] == -1).all()


def test_normalize_depth_per_frame() -> None:
    ramp = np.linspace(0, 1, 100, dtype=np.float32).reshape(1, 10, 10)
    d = np.concatenate([ramp * 5 + 2, ramp * 0.01 - 3])
    out = normalize_depth(d, "frame", 0.0, 1.0)
    np.testing.assert_allclose(out, np.concatenate([ramp, ramp]), atol=1e-5)
    spiky = ramp.copy()
    spiky[0, 0, 0] = 1000.0  # an outlier is clipped, not allowed to flatten the rest
    robust = normalize_depth(spiky, "frame", 0.02, 0.98)
    assert robust[0, 0, 0] == 1.0 and robust.min() == 0.0
    assert 0.3 < robust[0, 5, 0] < 0.7
    assert not normalize_depth(np.full((2, 4, 4), 7.0), "frame").any()  # constant → zeros


def test_normalize_depth_per_episode() -> None:
    ramp = np.linspace(0, 1, 16, dtype=np.float32).reshape(1, 4, 4)
    d = np.concatenate([ramp, ramp * 2, ramp * 10, ramp * 20])
    one = normalize_depth(d, "episode", 0.0, 1.0)
    np.testing.assert_allclose(one[3], ramp[0], atol=1e-6)
    np.testing.assert_allclose(one[0], ramp[0] / 20, atol=1e-6)
    two = normalize_depth(d, "episode", 0.0, 1.0, episode_ends=[2, 4])
    np.testing.assert_allclose(two[1], ramp[0], atol=1e-6)
    np.testing.assert_allclose(two[0], ramp[0] / 2, atol=1e-6)
    np.testing.assert_allclose(two[2], ramp[0] / 2, atol=1e-6)
    with pytest.raises(ValueError, match="low < high"):
        normalize_depth(d, "frame", 0.5, 0.5)
    for bad in ([2], [2, 2, 4], [2, 5]):  # short, empty episode, past the end
        with pytest.raises(ValueError, match="must increase and end at 4 frames"):
            normalize_depth(d, "episode", 0.0, 1.0, episode_ends=bad)


def test_encoder_depth_uses_configured_mode(tiny: Path, frames: np.ndarray) -> None:
    models = ModelsConfig(dir=str(tiny))
    e = SpatialSemanticEncoder(models, depth=DepthConfig(normalize="episode", low=0, high=1))
    raw = e.disparity(frames)
    np.testing.assert_array_equal(e.depth(frames), normalize_depth(raw, "episode", 0, 1))
    np.testing.assert_array_equal(
        e.depth(frames, episode_ends=[2, 5]), normalize_depth(raw, "episode", 0, 1, [2, 5])
    )
    per_frame = SpatialSemanticEncoder(models).depth(frames)
    np.testing.assert_array_equal(per_frame, normalize_depth(raw, "frame", 0.02, 0.98))
    assert (per_frame.reshape(5, -1).max(axis=1) == 1).all()


def test_provenance(enc: SpatialSemanticEncoder, tiny: Path) -> None:
    prov = enc.provenance()
    json.dumps(prov)
    assert prov["smoke_models"] is True and "NOT meaningful" in prov["warning"]
    assert set(prov["models"]) == {"detector", "segmenter", "depth"}
    sha = hashlib.sha256(b"model.safetensors")
    sha.update((tiny / "depth" / "model.safetensors").read_bytes())
    assert prov["models"]["depth"]["weights_sha256"] == sha.hexdigest()
    assert prov["models"]["depth"]["id"] == str(tiny / "depth")
    assert prov["segment"]["box_threshold"] == 0.0 and prov["segment"]["fuse_mode"] == "binary"
    assert prov["depth"]["normalize"] == "frame"
    depth_only = enc.provenance(["depth"])
    assert set(depth_only["models"]) == {"depth"} and "segment" not in depth_only


# -- CLI ----------------------------------------------------------------------------------------


def test_cli_models_tiny(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["models", "tiny", str(tmp_path / "m")]) == 0
    out = capsys.readouterr().out
    assert "SMOKE MODELS" in out and (tmp_path / "m" / "segmenter" / "config.json").is_file()
    assert main(["models", "tiny", str(tmp_path / "m")]) == 2  # exists, no --force
    assert "--force" in capsys.readouterr().err


def test_cli_models_download_calls_the_hub(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import huggingface_hub

    calls = []

    def fake(repo_id: str, revision: str, local_dir: str | None = None) -> str:
        calls.append((repo_id, revision, local_dir))
        return local_dir or f"/cache/{repo_id}"

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake)
    monkeypatch.chdir(tmp_path)
    assert main(["models", "download", "--dir", "m"]) == 0
    assert calls == [
        ("IDEA-Research/grounding-dino-tiny", "main", "m/detector"),
        ("facebook/sam2.1-hiera-tiny", "main", "m/segmenter"),
        ("depth-anything/Depth-Anything-V2-Small-hf", "main", "m/depth"),
    ]

    def offline(*args: object, **kwargs: object) -> str:
        raise OSError("offline")

    monkeypatch.setattr(huggingface_hub, "snapshot_download", offline)
    assert main(["models", "download"]) == 2
    assert "download failed" in capsys.readouterr().err


def test_cli_features_on_an_image(
    tiny: Path,
    tmp_path: Path,
    frames: np.ndarray,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    Image.fromarray(frames[0]).save(tmp_path / "f.png")
    out = tmp_path / "out.png"
    argv = ["features", str(tmp_path / "f.png"), "--prompt", PROMPT, "--out", str(out)]
    assert main([*argv, "--models-dir", str(tiny), "--box-threshold", "0.0"]) == 0
    captured = capsys.readouterr()
    # Said once, as a warning (the log is stderr outside pytest).
    assert caplog.text.count("SMOKE MODELS") == 1 and "not meaningful" in captured.out
    assert "detections" in captured.out
    with Image.open(out) as im:
        scale = -(-256 // 40)
        assert im.size == (3 * 56 * scale, 40 * scale + 14)
    before = out.read_bytes()
    assert main([*argv, "--models-dir", str(tiny)]) == 2  # the picture is there: --force
    assert "out.png: already exists; pass --force" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main([*argv, "--models-dir", str(tmp_path / "none"), "--force"]) == 2
    assert "s2 models download" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_cli_features_on_a_store(
    tiny: Path, tmp_path: Path, frames: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    store = tmp_path / "s.zarr"
    with StoreWriter(store, "imported") as w:
        w.add_array("agentview_image", frames.shape[1:], np.uint8)
        w.add_array("action", (2,), np.float32)
        w.append("agentview_image", frames)
        w.append("action", np.zeros((5, 2), np.float32))
        w.end_episode()
        w.commit(schema.provenance(params={}, source={}))
    out = tmp_path / "s.png"
    argv = ["features", str(store), "--prompt", PROMPT, "--out", str(out)]
    assert main([*argv, "--models-dir", str(tiny), "--frames", "0", "4"]) == 0
    assert "agentview_image[4]" in capsys.readouterr().out
    with Image.open(out) as im:
        assert im.size[1] == 2 * 40 * -(-256 // 40) + 14
    argv.append("--force")  # s.png exists now
    assert main([*argv, "--models-dir", str(tiny), "--frames", "9"]) == 2
    assert "out of range" in capsys.readouterr().err
    assert main([*argv, "--models-dir", str(tiny), "--camera", "nope"]) == 2


@pytest.mark.slow
def test_cli_features_degenerate_inputs(tiny: Path, tmp_path: Path, run_cli) -> None:
    """Odd frames and odd options: one line each, checked before any model runs where they can
    be; a single frame works."""
    from PIL import Image as PILImage

    one = tmp_path / "one.png"
    PILImage.fromarray(np.zeros((1, 1, 3), np.uint8)).save(one)
    line = tmp_path / "line.png"
    PILImage.fromarray(np.zeros((1, 500, 3), np.uint8)).save(line)
    base = ["features", "--prompt", PROMPT, "--models-dir", str(tiny)]
    rc, _, err = run_cli(*base[:1], one, *base[1:], "--out", tmp_path / "one-look.png")
    # A 1x1 frame: a picture, or (with models whose feature maps it collapses) one line.
    assert (rc == 0 and (tmp_path / "one-look.png").exists()) or (
        rc == 2 and "frames of 1x1 pixels cannot be prepared" in err.strip().splitlines()[-1]
    ), err
    rc, _, err = run_cli(*base[:1], line, *base[1:], "--out", tmp_path / "o.png")
    assert rc == 2 and "frames of 1x500 pixels cannot be prepared" in err.strip().splitlines()[-1]
    assert "Traceback" not in err
    missing = tmp_path / "no-models"
    for extra, want in [
        (["--out", tmp_path / "o.txt"], ".txt is not a picture format"),
        (["--out", one], "is the input"),
        (["--out", tmp_path / "o.png", "--box-threshold", "5"], "--box-threshold is 5.0"),
        (["--out", tmp_path / "o.png", "--params", tmp_path], "is a folder; give the params"),
    ]:
        # the models folder does not exist: these must fail before any model is looked for
        rc, _, err = run_cli("features", one, "--prompt", PROMPT, "--models-dir", missing, *extra)
        assert rc == 2 and want in err, err
    empty = tmp_path / "empty.zarr"
    with StoreWriter(empty, "imported") as w:  # arrays declared, no episode: 0 frames
        w.add_array("agentview_image", (8, 8, 3), np.uint8)
        w.add_array("action", (2,), np.float32)
        w.commit(schema.provenance(params={}, source={}))
    rc, _, err = run_cli(*base[:1], empty, *base[1:], "--out", tmp_path / "o.png")
    assert rc == 2 and "empty.zarr: has no frames to look at" in err, err
    single = tmp_path / "single.zarr"
    rng = np.random.default_rng(0)
    with StoreWriter(single, "imported") as w:
        w.write_episode(
            {
                "agentview_image": rng.integers(0, 256, (1, 64, 80, 3), dtype=np.uint8),
                "action": np.zeros((1, 2), np.float32),
            }
        )
        w.commit(schema.provenance(params={}, source={}))
    rc, out, err = run_cli(*base[:1], single, *base[1:], "--out", tmp_path / "single.png")
    assert rc == 0 and "agentview_image[0]" in out, err
