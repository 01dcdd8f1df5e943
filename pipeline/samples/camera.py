"""Camera-like frames for benchmarks and tests: the sample scene, textured and noisy.

The sample scene (pipeline.samples.scene) is drawn noise-free, with smooth textures, which any
compressor shrinks several times over; a real camera's frames are grainy and noisy, and compress
far less. Every
storage and import benchmark measures on these instead: a static per-camera texture (fine grain
of a few grey levels, what a table, a bowl and a spoon show at close range) plus fresh Gaussian
sensor noise in every frame (sigma NOISE_SIGMA grey levels, an indoor camera's).
"""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from pipeline.samples.scene import CAMERAS, Step, scoop_episode

NOISE_SIGMA = 2.0  # grey levels of per-frame sensor noise
TEXTURE_SIGMA = 6.0  # grey levels of the static surface texture
WIDE = (480, 640)  # a real camera's frame (H, W)


def texture(shape: tuple[int, int], seed: int) -> np.ndarray:
    """A static grain, (H, W, 1) float32: white noise smoothed over about two pixels."""
    rng = np.random.default_rng(seed)
    t: np.ndarray = rng.normal(0.0, 1.0, shape)
    for axis in (0, 1):  # a [1, 2, 1] / 4 blur along each axis, twice
        for _ in range(2):
            t = (np.roll(t, 1, axis) + 2 * t + np.roll(t, -1, axis)) / 4
    return (t * (TEXTURE_SIGMA / t.std()))[..., None].astype(np.float32)


class Camera:
    """Turns a flat-colour picture into a camera frame: texture, then per-frame sensor noise."""

    def __init__(self, shape: tuple[int, int], seed: int) -> None:
        self.grain = texture(shape, seed)
        self.rng = np.random.default_rng(seed + 1)

    def __call__(self, img: np.ndarray) -> np.ndarray:
        noise = self.rng.normal(0.0, NOISE_SIGMA, img.shape).astype(np.float32)
        return np.clip(img + self.grain + noise + 0.5, 0, 255).astype(np.uint8)


def realistic_episode(
    instance: str, n: int, seed: int, size: int = 128
) -> Iterator[tuple[Step, dict[str, np.ndarray]]]:
    """The steps of `scoop_episode`, each with its camera frames made camera-like."""
    cameras = {c: Camera((size, size), 1000 * seed + i) for i, c in enumerate(CAMERAS)}
    for step in scoop_episode(instance, n, seed=seed, size=size):
        yield step, {c: cameras[c](img) for c, img in step.images.items()}


def camera_frames(n: int, seed: int = 0) -> np.ndarray:
    """(n, 480, 640, 3) uint8: the wrist camera's view of the scene at real size.

    The scene is drawn at 160 px, enlarged 4x (bilinear: the smooth shapes of a close view) and
    cropped to 480 rows, then textured and made noisy at full resolution."""
    h, w = WIDE
    camera = Camera(WIDE, seed)
    out = np.empty((n, h, w, 3), np.uint8)
    top = (w - h) // 2
    for i, step in enumerate(scoop_episode("rice", n, seed, w // 4, [CAMERAS[2]])):
        big = cv2.resize(step.images[CAMERAS[2]], (w, w), interpolation=cv2.INTER_LINEAR)
        out[i] = camera(big[top : top + h])
    return out
