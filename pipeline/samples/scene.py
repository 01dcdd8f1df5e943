"""Procedurally drawn bowl-to-bowl scooping, for the synthetic sample recordings.

A spoon follows a scripted path: from its start over bowl A, down into the granules, up, over
bowl B, down (it tips the granules out), up and back. The actions are the spoon's velocities,
so a policy can learn them from the pictures. Instances differ only in the granules' colour
(light rice, dark cereal), which is what a prompt change (rice -> cereal) is about. Numpy only:
the HDF5 and bag sample writers both draw from here.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

GRANULE_COLOURS = {"rice": (236, 230, 208), "cereal": (122, 72, 30)}
INSTRUCTIONS = {
    "rice": "scoop the rice from the left bowl into the right bowl",
    "cereal": "scoop the cereal from the left bowl into the right bowl",
}
CAMERAS = ("robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand")
ACTION_DIM = 12  # RoboCasa: 3 pos + 3 rot velocity, gripper, 3 base, torso, base mode
FPS = 20.0


@dataclass(frozen=True)
class Step:
    """One time step: camera images and proprioception, and the action taken from it."""

    images: dict[str, np.ndarray]  # camera name -> (H, W, 3) uint8 RGB, upright
    eef_pos: np.ndarray  # (3,) spoon tip position, metres
    eef_quat: np.ndarray  # (4,) xyzw
    gripper_qpos: np.ndarray  # (2,)
    action: np.ndarray  # (12,)


def _path(rng: np.random.Generator, n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Spoon position (n, 3) through the key poses of one scoop, smoothly interpolated."""
    start = np.array([rng.uniform(-0.05, 0.05), rng.uniform(0.12, 0.18), 0.20])
    keys = np.array(
        [
            start,
            [a[0], a[1], 0.12],
            [a[0], a[1], 0.03],
            [a[0], a[1], 0.12],
            [b[0], b[1], 0.12],
            [b[0], b[1], 0.05],
            [b[0], b[1], 0.12],
            start,
        ]
    )
    # Uneven key times make demos differ in pace, as human demonstrations do.
    gaps = rng.uniform(0.7, 1.3, size=len(keys) - 1)
    times = np.concatenate([[0.0], np.cumsum(gaps)]) / gaps.sum()
    t = np.linspace(0.0, 1.0, n)
    seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(keys) - 2)
    u = (t - times[seg]) / (times[seg + 1] - times[seg])
    u = u * u * (3 - 2 * u)  # ease in and out of each key pose
    return keys[seg] + (keys[seg + 1] - keys[seg]) * u[:, None]


class _Painter:
    """Draws the scene from one camera: a fixed similarity transform of the table plane."""

    def __init__(self, size: int, centre: tuple[float, float], scale: float, tint: float) -> None:
        self.size = size
        self.centre = np.asarray(centre)
        self.scale = scale  # pixels per metre
        ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
        self.xs, self.ys = xs, ys
        self.tint = tint

    def to_px(self, p: np.ndarray) -> np.ndarray:
        return (p[:2] - self.centre) * self.scale + self.size / 2

    def disc(
        self,
        img: np.ndarray,
        centre: np.ndarray,
        radius: float,
        colour: tuple[int, ...],
        ring: float = 0.0,
    ) -> None:
        # Only the disc's bounding box is touched: drawing cost follows the disc, not the image.
        x0, x1 = max(0, int(centre[0] - radius)), min(self.size, int(centre[0] + radius) + 2)
        y0, y1 = max(0, int(centre[1] - radius)), min(self.size, int(centre[1] + radius) + 2)
        if x0 >= x1 or y0 >= y1:
            return
        xs, ys = self.xs[y0:y1, x0:x1], self.ys[y0:y1, x0:x1]
        d2 = (xs - centre[0]) ** 2 + (ys - centre[1]) ** 2
        inside = d2 <= radius**2
        if ring:
            inside &= d2 >= (radius - ring) ** 2
        img[y0:y1, x0:x1][inside] = colour

    def background(self, bowls: list[np.ndarray]) -> np.ndarray:
        img = np.empty((self.size, self.size, 3), np.uint8)
        wood = 150 + 20 * np.sin(self.ys / 5.0 + self.xs / 40.0)
        img[..., 0] = np.clip(wood * self.tint, 0, 255)
        img[..., 1] = np.clip(wood * 0.75 * self.tint, 0, 255)
        img[..., 2] = np.clip(wood * 0.5 * self.tint, 0, 255)
        for bowl in bowls:
            c = self.to_px(bowl)
            self.disc(img, c, 0.07 * self.scale, (176, 186, 200))
            self.disc(img, c, 0.07 * self.scale, (90, 110, 150), ring=0.012 * self.scale)
        return img


def scoop_episode(instance: str, n: int, seed: int, size: int = 128) -> Iterator[Step]:
    """Yield the `n` steps of one scooping demo of `instance` ('rice' or 'cereal')."""
    if instance not in GRANULE_COLOURS:
        raise ValueError(f"unknown instance {instance!r}")
    rng = np.random.default_rng(seed)
    colour = GRANULE_COLOURS[instance]
    a = np.array([-0.12 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0])
    b = np.array([0.12 + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0])
    pos = _path(rng, n + 1, a, b)
    vel = np.diff(pos, axis=0) * FPS
    painters = {
        CAMERAS[0]: _Painter(size, (-0.04, 0.0), 380.0, 1.0),
        CAMERAS[1]: _Painter(size, (0.04, 0.0), 380.0, 0.9),
        CAMERAS[2]: _Painter(size, (0.0, 0.0), 300.0, 1.1),
    }
    backgrounds = {k: p.background([a, b]) for k, p in painters.items()}
    grains = rng.normal(0.0, 0.025, size=(60, 2))
    grains = grains[np.linalg.norm(grains, axis=1) < 0.05]
    moved = 0.0  # fraction of granules carried over so far
    tables: dict[tuple[str, int], np.ndarray] = {}
    for t in range(n):
        p = pos[t]
        near_a = np.linalg.norm(p[:2] - a[:2]) < 0.02 and p[2] < 0.05
        near_b = np.linalg.norm(p[:2] - b[:2]) < 0.02 and p[2] < 0.07
        loaded = (
            moved < 1.0
            and not near_b
            and t > 0
            and pos[:t, 2].min() < 0.05
            and (pos[: t + 1, 0][pos[: t + 1, 2] < 0.07].max(initial=-1) < 0.0)
        )
        if near_b and pos[:t, 2].min() < 0.05:
            moved = min(1.0, moved + 0.15)
        images = {}
        keep = int(len(grains) * (1 - 0.5 * moved))
        for cam, painter in painters.items():
            if (cam, keep) not in tables:  # granules change only when a scoop lands
                table = backgrounds[cam].copy()
                for g in grains[:keep]:
                    painter.disc(table, painter.to_px(a + np.r_[g, 0]), 2.2, colour)
                for g in grains[keep:]:
                    painter.disc(table, painter.to_px(b + np.r_[g, 0]), 2.2, colour)
                tables[(cam, keep)] = table
            img = tables[(cam, keep)].copy()
            tip = painter.to_px(p)
            handle = tip + np.array([0.0, 0.09]) * painter.scale
            r = (0.02 + 0.06 * p[2]) * painter.scale  # nearer the camera, bigger
            for s in np.linspace(0, 1, 8):
                painter.disc(img, tip + (handle - tip) * s, max(1.5, r * 0.3), (170, 172, 180))
            painter.disc(img, tip, r, (190, 192, 200))
            if loaded or near_a:
                painter.disc(img, tip, r * 0.6, colour)
            images[cam] = img
        action = np.zeros(ACTION_DIM, np.float32)
        action[:3] = vel[t]
        action[6] = -1.0  # gripper stays closed on the spoon
        action[11] = -1.0  # base mode: arm control
        yield Step(
            images=images,
            eef_pos=p.astype(np.float32),
            eef_quat=np.array([1.0, 0.0, 0.0, 0.0], np.float32),
            gripper_qpos=np.array([0.02, -0.02], np.float32),
            action=action,
        )
