"""What the project promises about model outputs, as the tests check it: the one place the
tolerances live (docs/DESIGN.md, "What is reproducible").

Exact, everywhere: everything that is not a model output (imported frames, low-dim, actions,
episode meta, ground-truth features, assembled arrays copied from their inputs). Exact on one
machine: a model stage's store for the same inputs, params, weights and torch thread count,
whatever `frames_per_task`, the executor (Ray or local) or the number of actors, since every
frame meets the same batch. Across batch compositions (a deployed policy's two frames against
the stage's batches), thread counts and CPUs, model outputs agree within these tolerances:

- depth (normalised, float16 in [0, 1]): every value within one float16 step of the other
  (the step at the larger of the two; float32 noise in the model rounds to one step at most);
- masks: at least `MASK_PIXELS` of every frame's pixels agree (a logit that is within float
  noise of 0 can flip a boundary pixel);
- detections: the same count and labels per frame, boxes within `BOX_PIXELS`, scores within
  `SCORE` (a score within float noise of a threshold could add or drop a detection; the tests'
  inputs keep clear of that).
"""

from __future__ import annotations

import numpy as np

from pipeline import schema

MASK_PIXELS = 0.995  # fraction of a frame's pixels that agree
BOX_PIXELS = 1e-2  # frame pixels
SCORE = 1e-4


def float16_steps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    """How many float16 steps apart each pair is (the step at the larger magnitude)."""
    a = np.asarray(got, np.float16).astype(np.float32)
    b = np.asarray(want, np.float16).astype(np.float32)
    step = np.spacing(np.maximum(np.abs(a), np.abs(b)).astype(np.float16)).astype(np.float32)
    return np.abs(a - b) / step


def assert_depth_agrees(got: np.ndarray, want: np.ndarray) -> None:
    """Normalised depth (N, H, W): every value within one float16 step."""
    assert got.shape == want.shape, (got.shape, want.shape)
    steps = float16_steps(got, want)
    worst = float(steps.max(initial=0.0))
    assert worst <= 1.0, f"{int((steps > 1).sum())} depth values > 1 float16 step apart ({worst})"


def assert_masks_agree(got: np.ndarray, want: np.ndarray) -> None:
    """Masks (N, H, W) as stored (uint8) or as z_f (float): MASK_PIXELS of each frame agree."""
    assert got.shape == want.shape, (got.shape, want.shape)
    same = (np.asarray(got) == np.asarray(want)).reshape(len(got), -1).mean(axis=1)
    worst = float(same.min(initial=1.0))
    assert worst >= MASK_PIXELS, f"a frame's masks agree on only {worst:.4f} of its pixels"


def assert_detections_agree(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    """Detections (`boxes`, `scores`, `labels`, `count`, as `schema.detection_keys` names them
    without the camera): counts and labels equal, boxes and scores within tolerance."""
    np.testing.assert_array_equal(got["count"], want["count"])
    np.testing.assert_array_equal(got["labels"], want["labels"])
    np.testing.assert_allclose(got["boxes"], want["boxes"], rtol=0, atol=BOX_PIXELS)
    np.testing.assert_allclose(got["scores"], want["scores"], rtol=0, atol=SCORE)


def assert_spatial_semantic_agrees(
    got: np.ndarray, want: np.ndarray, channels: list[str] | tuple[str, ...] = schema.CHANNELS
) -> None:
    """Observations (N, C, H, W) float16 with `channels` ("mask", "depth") in that order."""
    assert got.shape == want.shape and got.dtype == want.dtype, (got.shape, want.shape)
    for c, name in enumerate(channels):
        if name == "mask":
            assert_masks_agree(got[:, c], want[:, c])
        else:
            assert_depth_agrees(got[:, c], want[:, c])
