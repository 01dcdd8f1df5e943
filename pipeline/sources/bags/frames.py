"""Aligned frames into the store: one image decoded per message, vectors checked, appended.

The resampler (`resample.py`) hands over each grid frame as the raw image message and the
state / action vectors it chose; the image is deserialized and decoded only when a frame uses
it, and once per message however many frames repeat it, so memory follows the output frame
size, not the bag.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from pipeline.config import BagSourceConfig
from pipeline.errors import SourceError
from pipeline.sources.bags.files import Bag
from pipeline.sources.bags.images import Resizer, decode_image, parse_size
from pipeline.sources.bags.reading import deserialize
from pipeline.sources.nonfinite import NonFinite
from pipeline.store import StoreWriter

MAX_FRAMES_PER_IMAGE = 50  # upsampling beyond this is a mistake (or a far-off stamp)
MIN_FRAME_LIMIT = 1000


def _at(where: str) -> Callable[[int], str]:
    return lambda row: where


class FrameSink:
    """Appends aligned frames to the store; arrays are declared from the first frame.

    Vectors pass the importers' one non-finite policy (`NonFinite`), and an episode may make
    at most `MAX_FRAMES_PER_IMAGE` frames per image message (a far-off stamp with a huge
    tolerance would otherwise repeat one image for years of grid)."""

    def __init__(self, writer: StoreWriter, cfg: BagSourceConfig) -> None:
        self.writer = writer
        self.key = cfg.image_key
        self.resize = Resizer(parse_size(cfg.size))
        self.fps = cfg.fps
        self.shape: tuple[int, ...] | None = None
        self.reader: AnyReader | None = None
        self.bag: Bag | None = None
        self.last: tuple[bytes, np.ndarray] | None = None  # one image decoded per message
        self.finite = NonFinite(cfg.on_nonfinite)
        self.topics = {"state": cfg.state_topic, "action": cfg.action_topic}
        self.frames = self.limit = self.images = self.t0 = 0

    def begin(self, reader: AnyReader, bag: Bag, images: int, t0: int) -> None:
        """A new episode of `images` image messages, whose grid starts at `t0`."""
        self.reader, self.bag, self.last, self.t0 = reader, bag, None, t0
        self.finite = NonFinite(self.finite.policy)
        self.images = images
        self.frames, self.limit = 0, max(MIN_FRAME_LIMIT, MAX_FRAMES_PER_IMAGE * images)

    def frame(self, g: int, values: dict[str, Any]) -> None:
        raw, conn = values["image"]
        assert self.reader is not None and self.bag is not None
        self.frames += 1
        if self.frames > self.limit:
            raise SourceError(
                f"{self.bag.path}: --fps {self.fps:g} makes more than {self.limit} frames of "
                f"{self.images} images; lower --fps or --tolerance, "
                "or look for a message whose time stamp is far from the others (s2 bags info)"
            )
        if self.last is None or self.last[0] is not raw:
            where = f"{self.bag.path}: {conn.topic}"
            msg = deserialize(self.reader, raw, conn, self.bag)
            self.last = (raw, self.resize(decode_image(msg, where), where))
        img = self.last[1]
        with np.errstate(over="ignore"):  # beyond float32: inf, which `finite` reports
            vectors = {
                r: values[r][None].astype(np.float32) for r in ("state", "action") if r in values
            }
        for role, rows in vectors.items():
            where = f"{self.bag.path}: {self.topics[role]} at grid time {(g - self.t0) / 1e9:.3f} s"
            self.finite.check(role, rows, _at(where))
        if self.shape is None:
            self.shape = img.shape
            self.writer.add_array(self.key, img.shape, np.uint8)
            for role, rows in vectors.items():
                self.writer.add_array(role, rows.shape[1:], np.float32)
        self.writer.append(self.key, img[None])
        for role, rows in vectors.items():
            self.writer.append(role, rows)
