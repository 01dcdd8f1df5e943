"""segment.mode track on tiny models: where the detector runs, the layout, determinism, and the
video model loading from the segmenter's own folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.config import ModelRef, ModelsConfig, SegmentConfig
from pipeline.errors import ModelError
from pipeline.features import tracking
from pipeline.features.encoder import MaskResult, SpatialSemanticEncoder
from pipeline.features.models.grounded_sam2 import Sam2
from pipeline.features.models.loading import resolve
from pipeline.features.models.sam2_video import Sam2Video
from pipeline.features.tracking import (
    REDETECT_AREA_FRACTION,
    Tracker,
    mask_boxes,
    redetect,
    track,
)
from pipeline.prompt import Prompt

PROMPT = "rice. bowl."
CPU = torch.device("cpu")
FIELDS = ("mask", "boxes", "scores", "labels", "counts")


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    rng = np.random.default_rng(3)
    f = rng.integers(0, 256, (13, 40, 56, 3), dtype=np.uint8)
    f[:, 8:24, 10:30] = (200, 180, 40)
    return f


def encoder(tiny: Path, **segment: object) -> SpatialSemanticEncoder:
    base: dict[str, object] = {"box_threshold": 0.0, "max_detections": 3, "mode": "track"}
    return SpatialSemanticEncoder(
        ModelsConfig(dir=str(tiny)),
        SegmentConfig(**{**base, **segment}),
        None,  # type: ignore[arg-type]
    )


def same(a: MaskResult, b: MaskResult) -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize(
    ("every", "want"), [(1, list(range(13))), (4, [0, 4, 8, 12]), (10, [0, 10])]
)
@pytest.mark.slow
def test_the_detector_runs_on_the_first_frame_and_every_n(
    tiny: Path,
    frames: np.ndarray,
    every: int,
    want: list[int],
    monkeypatch: pytest.MonkeyPatch,
    one_torch_thread: None,
) -> None:
    unpatched = track(encoder(tiny, redetect_every=every), frames, PROMPT).detected
    assert set(want) <= set(unpatched)  # the schedule, and maybe frames after an area loss
    monkeypatch.setattr(tracking, "REDETECT_AREA_FRACTION", 0.0)  # the schedule alone
    enc = encoder(tiny, redetect_every=every)
    seen: list[int] = []
    calls = enc.detector.detect

    def spy(batch: np.ndarray, *args: object) -> object:
        seen.append(len(batch))
        return calls(batch, *args)  # type: ignore[arg-type]

    enc.detector.detect = spy  # type: ignore[method-assign]
    result = track(enc, frames, PROMPT)
    assert result.detected == want
    assert seen == [1] * len(want)  # one frame a call, only on those frames
    assert result.masks.counts[want].tolist() == [3] * len(want)  # box threshold 0: K boxes


@pytest.mark.slow
def test_the_layout_is_frame_modes(tiny: Path, frames: np.ndarray, one_torch_thread: None) -> None:
    result = track(encoder(tiny, redetect_every=5, per_class=True), frames, PROMPT)
    tracked = result.masks
    frame = encoder(tiny, mode="frame", per_class=True).masks(frames, PROMPT)
    for name in (*FIELDS, "per_class"):
        a, b = getattr(tracked, name), getattr(frame, name)
        assert (a.shape, a.dtype) == (b.shape, b.dtype), name
    assert tracked.classes == frame.classes and len(tracked.phrases) == len(frames)
    # Rows past the count are padding, as in frame mode; a tracked frame's boxes bound its
    # objects' masks, and its labels and scores are those of the detection they came from.
    for i in range(len(frames)):
        n = int(tracked.counts[i])
        assert (tracked.labels[i, n:] == -1).all() and not tracked.boxes[i, n:].any()
        last = max(d for d in result.detected if d <= i)
        assert set(tracked.labels[i, :n].tolist()) <= set(tracked.labels[last].tolist())
        assert set(tracked.scores[i, :n].tolist()) <= set(tracked.scores[last].tolist())
    assert tracked.mask.min() >= 0 and tracked.mask.max() <= 1 and tracked.mask.any()


@pytest.mark.slow
def test_tracking_is_deterministic_and_chunks_do_not_matter(
    tiny: Path, frames: np.ndarray, one_torch_thread: None
) -> None:
    enc = encoder(tiny, redetect_every=4)
    first = track(enc, frames, PROMPT)
    again = track(encoder(tiny, redetect_every=4), frames, PROMPT)  # a fresh load
    same(first.masks, again.masks)
    assert first.detected == again.detected
    tracker = Tracker(enc, Prompt.parse(PROMPT))
    parts = [tracker.feed(frames[a:b]) for a, b in ((0, 3), (3, 4), (4, 13))]
    for name in FIELDS:
        joined = np.concatenate([getattr(p, name) for p in parts])
        np.testing.assert_array_equal(joined, getattr(first.masks, name), err_msg=name)
    assert tracker.detected == first.detected


def test_masks_that_lose_most_of_their_area_are_detected_again(
    tiny: Path, frames: np.ndarray, monkeypatch: pytest.MonkeyPatch, one_torch_thread: None
) -> None:
    enc = encoder(tiny, redetect_every=100)
    video = enc.video_segmenter
    step = video.step
    at_detection: dict[str, torch.Tensor] = {}

    def shrinking(track: object, frame: np.ndarray) -> torch.Tensor:
        logits = step(track, frame)  # type: ignore[arg-type]
        if not at_detection:  # the prompted frame: masks of known area
            out = torch.full_like(logits, -1.0)
            out[:, :20, :] = 1.0  # 20 x 56 pixels each
            at_detection["area"] = out
            return out
        out = at_detection["area"].clone()
        if tracked["n"] == 5:  # the 6th frame after the detection keeps under half
            out[:, 9:, :] = -1.0  # 9 of 20 rows kept: 45%
        tracked["n"] += 1
        return out

    tracked = {"n": 0}
    monkeypatch.setattr(video, "step", shrinking)
    result = track(enc, frames, PROMPT)
    assert REDETECT_AREA_FRACTION == 0.5
    # Frame 0 detected; frames 1..5 keep their area, frame 6 keeps 45%: frame 7 detects.
    assert result.detected[:2] == [0, 7]
    assert result.masks.boxes[6, 0].tolist() == [0, 0, 56, 9]  # the bounding box of its mask


def test_redetect_rule() -> None:
    assert redetect(10, 10, 100, 100) and not redetect(9, 10, 100, 100)
    assert redetect(1, 10, 49, 100) and not redetect(1, 10, 50, 100)
    assert not redetect(1, 10, 0, 0)  # nothing was found: wait for the next scheduled detection


def test_mask_boxes_are_pixel_edges() -> None:
    m = torch.zeros((2, 6, 8), dtype=torch.bool)
    m[0, 2, 3] = True
    m[0, 4, 5] = True
    assert mask_boxes(m).tolist() == [[3, 2, 6, 5], [0, 0, 0, 0]]


def test_nothing_detected_tracks_nothing(tiny: Path, frames: np.ndarray) -> None:
    enc = encoder(tiny, box_threshold=1.0, redetect_every=6)
    result = track(enc, frames, PROMPT)
    assert result.detected == [0, 6, 12]
    assert not result.masks.counts.any() and not result.masks.mask.any()
    assert enc._video is None  # no box, no video model loaded


def test_one_folder_serves_the_image_and_the_video_model(tiny: Path, tmp_path: Path) -> None:
    """The tiny segmenter is saved as the Hub's facebook/sam2.1-hiera-* are (model_type
    sam2_video): Sam2Model loads its image part, Sam2VideoModel all of it, and the two share
    the image weights exactly. An image-only checkpoint cannot track: refused, said why."""
    folder = tiny / "segmenter"
    assert json.loads((folder / "config.json").read_text())["model_type"] == "sam2_video"
    model = resolve(ModelsConfig(dir=str(tiny)), "segmenter")
    image, video = Sam2(model, CPU).model.state_dict(), Sam2Video(model, CPU).model.state_dict()
    assert set(image) < set(video)
    assert all(torch.equal(image[k], video[k]) for k in image)
    assert any(k.startswith("memory_attention.") for k in video)

    from transformers import Sam2Model

    image_only = tmp_path / "image_only"
    shutil.copytree(folder, image_only)
    Sam2Model.from_pretrained(folder).save_pretrained(image_only)
    ref = resolve(ModelsConfig(segmenter=ModelRef(str(image_only))), "segmenter")
    Sam2(ref, CPU)  # the image model loads it
    with pytest.raises(ModelError, match=r"image model only.*segment\.mode: track"):
        Sam2Video(ref, CPU)
