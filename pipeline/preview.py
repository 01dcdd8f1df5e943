"""Pictures of what a dataset holds: RGB | mask over RGB | depth, so a person sees at a glance
whether a prompt works. A grid of frames to PNG, or one episode to MP4.

The store may be a dataset (its RGB comes from the imported store its provenance names), a
mask or depth store, or an imported store (RGB only). Everything drawn comes from the stores,
none of it from the models, so a preview shows exactly what a policy will train on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import schema
from pipeline.errors import ConfigError, StoreError
from pipeline.store import Store
from pipeline.store.outputs import PICTURE, check_output, claim_output, is_picture

# A small perceptual colour map (viridis anchors) for depth: near is bright.
_VIRIDIS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float32
)
RED = np.array([255, 40, 40], np.float32)
MIN_SIDE = 192  # small frames are enlarged to this so labels stay legible


def colorize(depth: np.ndarray) -> np.ndarray:
    """(H,W) in [0,1] → (H,W,3) uint8."""
    x = np.clip(np.nan_to_num(depth.astype(np.float32)), 0, 1) * (len(_VIRIDIS) - 1)
    i = np.minimum(x.astype(int), len(_VIRIDIS) - 2)
    t = (x - i)[..., None]
    return ((1 - t) * _VIRIDIS[i] + t * _VIRIDIS[i + 1]).astype(np.uint8)


def overlay(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The frame dimmed, the mask (H,W in [0,1]) painted red over it."""
    m = np.clip(mask.astype(np.float32), 0, 1)[..., None]
    out = rgb.astype(np.float32) * (1 - 0.6 * m) * 0.7 + m * 0.6 * RED
    return out.clip(0, 255).astype(np.uint8)


@dataclass
class Panels:
    """What is drawn for a set of frames: any of the three may be missing from a store."""

    rgb: np.ndarray | None  # (n, H, W, 3) uint8
    mask: np.ndarray | None  # (n, H, W) float in [0, 1]
    depth: np.ndarray | None  # (n, H, W) float in [0, 1]
    titles: list[str]
    notes: list[str]  # prompt, smoke warning, ...

    def row(self, i: int) -> list[np.ndarray]:
        shape = next(a.shape[1:3] for a in (self.rgb, self.mask, self.depth) if a is not None)
        rgb = self.rgb[i] if self.rgb is not None else np.zeros((*shape, 3), np.uint8)
        row = [rgb]
        if self.mask is not None:
            row.append(overlay(rgb, self.mask[i]))
        if self.depth is not None:
            row.append(colorize(self.depth[i]))
        return row


def ground_truth_channels(attrs: dict[str, Any], kind: str) -> list[str]:
    """Which of a store's channels came from a simulator's ground truth, not from models: a mask
    or depth store says so itself, a dataset through its `segment` / `depth` settings."""
    if kind in ("mask", "depth"):
        return [kind] if attrs.get(schema.ATTR_GROUND_TRUTH) else []
    methods = {"mask": attrs.get("segment"), "depth": attrs.get("depth")}
    return [c for c, m in methods.items() if (m or {}).get("method") == "ground_truth"]


class PreviewSource:
    """Finds the RGB, mask and depth arrays behind a store, for one camera."""

    def __init__(self, path: Path, camera: str | None = None, imported: Path | None = None) -> None:
        self.store = Store(path)
        kind = self.store.kind
        self.rgb_store = self.store if kind == "imported" else self._imported(imported)
        cams = list(self.store.attrs.get(schema.ATTR_CAMERAS) or [])
        if kind == "imported":
            cams = self.store.cameras()
        if not cams:
            raise StoreError(f"{path}: names no camera to preview")
        if camera is not None and camera not in cams:
            raise ConfigError(f"--camera {camera!r}: {path} has {', '.join(cams)}")
        self.cameras = cams
        self.camera = camera or cams[0]
        self.notes = []
        if self.store.attrs.get("prompt"):
            self.notes.append(f"prompt {self.store.attrs['prompt']!r}")
        if self.store.attrs.get(schema.ATTR_SMOKE):
            self.notes.append("SMOKE MODELS - NOT MEANINGFUL")
        truth = ground_truth_channels(self.store.attrs, kind)
        if truth:
            self.notes.append(f"GROUND TRUTH {' + '.join(truth)} (the simulator's)")

    def _imported(self, given: Path | None) -> Store | None:
        if given is not None:
            imported = Store(given, "imported")
            self.store.check_input(
                "imported", imported, "give the imported store it was built from"
            )
            return imported
        where = self.store.input_path("imported")
        # None: previews without RGB rather than fail; masks and depth still show.
        return Store(where, "imported") if where is not None else None

    def panels(self, indices: list[int]) -> Panels:
        s, cam, kind = self.store, self.camera, self.store.kind

        def rows(key: str) -> np.ndarray:
            return s.read_at(key, indices).astype(np.float32)

        rgb = self.rgb_store.frames(cam, indices) if self.rgb_store is not None else None
        mask = depth = None
        if kind == "dataset":
            z = rows(schema.spatial_semantic_key(cam))
            mask, depth = z[:, 0], z[:, 1]
        elif kind == "mask":
            mask = rows(schema.mask_key(cam)) / np.float32(schema.MASK_SCALE)
        elif kind == "depth":
            depth = rows(schema.depth_key(cam))
        ends = s.episode_ends
        names = s.episode_names
        titles = []
        for i in indices:
            ep = int(np.searchsorted(ends, i, side="right"))
            start = int(ends[ep - 1]) if ep else 0
            titles.append(f"{names[ep] or f'episode {ep}'} t={i - start}")
        return Panels(rgb, mask, depth, titles, self.notes)


def grid_indices(store: Store, frames: int) -> list[int]:
    """`frames` indices spread over the episodes: first, middle and last frames of each."""
    if store.n_frames == 0:
        raise StoreError(f"{store.path}: has no frames to preview")
    n = min(frames, store.n_frames)
    return sorted({round(float(x)) for x in np.linspace(0, store.n_frames - 1, n)})


def _canvas(rows: list[list[np.ndarray]], titles: list[str], notes: list[str]) -> np.ndarray:
    from PIL import Image, ImageDraw

    h, w = rows[0][0].shape[:2]
    scale = max(1, -(-MIN_SIDE // h))
    sh, sw, top = h * scale, w * scale, 14
    banner = 14 if notes else 0
    canvas = Image.new("RGB", (len(rows[0]) * sw, banner + len(rows) * (sh + top)), (0, 0, 0))
    draw = ImageDraw.Draw(canvas)
    if notes:
        colour = (255, 64, 64) if any("SMOKE" in n for n in notes) else (230, 230, 230)
        draw.text((2, 1), " | ".join(notes), fill=colour)
    for r, (row, title) in enumerate(zip(rows, titles, strict=True)):
        y = banner + r * (sh + top)
        draw.text((2, y + 1), title, fill=(230, 230, 230))
        for c, panel in enumerate(row):
            im = Image.fromarray(panel).resize((sw, sh), Image.Resampling.NEAREST)
            canvas.paste(im, (c * sw, y + top))
    return np.asarray(canvas)


def write_png(
    source: PreviewSource, out: Path, frames: int = 8, *, force: bool = False
) -> list[int]:
    """A grid of `frames` frames to `out` (PNG); returns the frame indices drawn. An existing
    `out` needs `force` (the output rules of `pipeline.store.outputs`)."""
    from PIL import Image

    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out {out}: a grid preview is a .png (a video: --episode N, .mp4)")
    check_picture(source, out, force)
    indices = grid_indices(source.store, frames)
    p = source.panels(indices)
    picture = _canvas([p.row(i) for i in range(len(indices))], p.titles, p.notes)
    _atomic(source, out, force, lambda tmp: Image.fromarray(picture).save(tmp, format="PNG"))
    return indices


def write_mp4(
    source: PreviewSource, out: Path, episode: int, fps: float = 10.0, *, force: bool = False
) -> int:
    """Episode `episode` as an MP4 video, one preview row per frame; returns the frame count."""
    import cv2

    if out.suffix.lower() != ".mp4":
        raise ConfigError(f"--out {out}: an episode preview is an .mp4")
    check_picture(source, out, force)
    store = source.store
    if not 0 <= episode < store.n_episodes:
        raise ConfigError(f"--episode {episode}: {store.path} has {store.n_episodes} episodes")
    sl = store.episode_slice(episode)

    def write(tmp: Path) -> None:
        writer = None
        try:
            for start in range(sl.start, sl.stop, 64):  # bounded memory: 64 frames at a time
                indices = list(range(start, min(sl.stop, start + 64)))
                p = source.panels(indices)
                for i in range(len(indices)):
                    img = _canvas([p.row(i)], [p.titles[i]], p.notes)
                    img = img[: img.shape[0] // 2 * 2, : img.shape[1] // 2 * 2]  # even sides
                    if writer is None:
                        fourcc = cv2.VideoWriter.fourcc(*"mp4v")
                        writer = cv2.VideoWriter(str(tmp), fourcc, fps, img.shape[1::-1])
                        if not writer.isOpened():
                            raise StoreError(
                                f"{out}: OpenCV cannot write MP4 video here (a full disk, or "
                                "an OpenCV without MP4?); free some space and run again"
                            )
                    writer.write(np.ascontiguousarray(img[..., ::-1]))
        finally:
            if writer is not None:
                writer.release()
        _check_video(out, tmp, sl.stop - sl.start)

    _atomic(source, out, force, write)
    return sl.stop - sl.start


def _check_video(out: Path, tmp: Path, frames: int) -> None:
    """OpenCV says nothing when a write fails (a full disk): read the count back."""
    import cv2

    cap = cv2.VideoCapture(str(tmp))
    try:
        got = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    if got != frames:
        raise StoreError(
            f"{out}: OpenCV wrote {got} of {frames} frames (a full disk?); free some space and "
            "run again"
        )


def _inputs(source: PreviewSource) -> list[Path]:
    return [s.path for s in (source.store, source.rgb_store) if s is not None]


def check_picture(source: PreviewSource, out: Path, force: bool) -> None:
    """The output rules for a picture (`check_output`): not an input, an existing file only
    with `force` and only if it is a picture, into a folder that exists."""
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a folder; give a file name such as {out / 'p.png'}")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: folder {out.parent} does not exist")
    check_output(out, inputs=_inputs(source), force=force, owned=is_picture, what=PICTURE)


def _atomic(source: PreviewSource, out: Path, force: bool, write: Callable[[Path], None]) -> None:
    """Write through a partial sibling, renamed into place under the output's lock
    (`claim_output`): no half-written picture, no two writers, nothing left on an error."""
    claim = claim_output(
        out,
        inputs=_inputs(source),
        force=force,
        owned=is_picture,
        what=PICTURE,
        suffix=out.suffix,
    )
    with claim:
        write(claim.tmp)
        claim.commit()
