"""Image messages as RGB frames: decoding sensor_msgs Image / CompressedImage, one size.

Raw images of every encoding rosbags-image knows (8- and 16-bit, Bayer, YUV; row padding
dropped first) and compressed ones (JPEG, PNG, ...; not compressedDepth) become (H, W, 3) uint8
RGB; an import's frames all have one size: `--size HxW` (resized), or the first image's.
"""

from __future__ import annotations

import re
from dataclasses import replace
from typing import Any

import cv2
import numpy as np
from rosbags.image import ImageError, compressed_image_to_cvimage, message_to_cvimage
from rosbags.image.image import to_cvtype

from pipeline.errors import ConfigError, SourceError
from pipeline.sources.bags.reading import first_line

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
MAX_SIDE = 8192  # pixels: --size beyond 8K a side is a typo, not a camera


def parse_size(size: str | None) -> tuple[int, int] | None:
    """'HxW' -> (H, W)."""
    if size is None:
        return None
    m = re.fullmatch(r"\s*(\d{1,6})\s*[xX]\s*(\d{1,6})\s*", size)
    if not m or 0 in (h := int(m[1]), w := int(m[2])):
        raise ConfigError(f"size {size[:40]!r}: expected HxW in pixels, e.g. 240x320")
    if max(h, w) > MAX_SIDE:
        raise ConfigError(f"size {size!r}: at most {MAX_SIDE} pixels a side")
    return h, w


def decode_image(msg: Any, where: str) -> np.ndarray:
    """An Image or CompressedImage message as (H, W, 3) uint8 RGB."""
    if hasattr(msg, "format"):
        fmt = str(msg.format)
        if "compresseddepth" in fmt.lower().replace(" ", ""):
            raise SourceError(f"{where}: compressedDepth images are not supported")
        try:
            img = compressed_image_to_cvimage(msg)  # BGR(A) or grey, as encoded
        except (AssertionError, cv2.error) as exc:
            raise SourceError(
                f"{where}: cannot decode a CompressedImage of format {fmt!r}"
            ) from exc
        if img is None or img.size == 0:
            raise SourceError(f"{where}: cannot decode a CompressedImage of format {fmt!r}")
        if img.dtype != np.uint8:
            img = (img // 257).astype(np.uint8)
        channels = 1 if img.ndim == 2 else img.shape[2]
        codes = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}
        return np.asarray(cv2.cvtColor(img, codes[channels]))
    encoding = str(msg.encoding)
    if msg.width == 0 or msg.height == 0:
        raise SourceError(f"{where}: an image is {msg.height}x{msg.width} pixels (empty)")
    try:
        img = message_to_cvimage(_unpadded(msg, where), "rgb8")
    except (ImageError, cv2.error, ValueError, TypeError) as exc:
        raise SourceError(
            f"{where}: unsupported image encoding {encoding!r} ({first_line(exc)}); "
            "supported: rgb8, bgr8, mono8, rgba8, bgra8 and their 16-bit, Bayer and YUV kin"
        ) from exc
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise SourceError(f"{where}: image encoding {encoding!r} does not convert to RGB")
    return img


def _unpadded(msg: Any, where: str) -> Any:
    """Drop row padding (step > width * pixel size), which rosbags-image does not expect."""
    _, _, typestr, channels = to_cvtype(str(msg.encoding))
    row = msg.width * channels * np.dtype(typestr).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < row or data.size < msg.step * msg.height:
        raise SourceError(
            f"{where}: image data ({data.size} bytes, step {msg.step}) is too short for "
            f"{msg.height}x{msg.width} {msg.encoding}"
        )
    if msg.step == row:
        return msg
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    return replace(msg, data=np.ascontiguousarray(rows).ravel(), step=row)


class Resizer:
    """Every frame of an import at one size: `size` (H, W), or else the first image's."""

    def __init__(self, size: tuple[int, int] | None) -> None:
        self.size = size
        self.native: tuple[int, int] | None = None

    def __call__(self, img: np.ndarray, where: str) -> np.ndarray:
        h, w = img.shape[:2]
        if self.size is not None:
            if (h, w) == self.size:
                return img
            shrink = h * w > self.size[0] * self.size[1]
            method = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            return np.asarray(cv2.resize(img, self.size[::-1], interpolation=method))
        if self.native is None:
            self.native = (h, w)
        elif (h, w) != self.native:
            raise SourceError(
                f"{where}: an image is {h}x{w}, earlier ones were "
                f"{self.native[0]}x{self.native[1]}; pass --size HxW (size: HxW) to resize all"
            )
        return img
