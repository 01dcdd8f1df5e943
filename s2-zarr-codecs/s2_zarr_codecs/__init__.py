"""Zarr v3 codecs for camera frames: those s2-pipeline stores use, as a package of their own.

zarr-python 3.1.6 decodes only the codecs it registers, and neither imagecodecs 2026.3.6 (numcodecs
classes only) nor PyAV (no zarr support) registers any. This package registers two array-to-bytes
codecs through the `zarr.codecs` entry points, so that with it installed a plain
`zarr.open_group(path)` reads every array of an s2-pipeline store, without s2-pipeline:

- `imagecodecs_jpegxl`: each chunk one JPEG-XL image (several frames: one multi-frame image),
  lossless by default. The name and configuration keys are those of imagecodecs' own zarr 3 codec
  in its later releases.
- `s2_h264`: each chunk of T frames one H.264 stream (Annex B) of T frames, the first an IDR
  frame, coded by libx264 in RGB (no chroma subsampling) at a constant rate factor: lossy, with
  motion-compensated prediction between the frames of a chunk.
- `s2_delta_zstd`: each chunk of T frames, every frame but the first replaced by its difference
  from the frame before (modulo 256, so exact), then zstd over the whole chunk: lossless, and
  what still or slowly moving parts of a recording have in common from frame to frame costs
  almost nothing.

Chunks are uint8 (T, H, W, 3) RGB (JPEG-XL also takes (T, H, W) grey). `encode_frames` and
`decode_frames` are the whole codec, so a writer that builds shards itself calls exactly what zarr
calls when it reads them.
"""

from __future__ import annotations

import asyncio
import dataclasses
import fractions
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from zarr.abc.codec import ArrayBytesCodec
from zarr.core.common import parse_named_configuration

if TYPE_CHECKING:
    from typing import Self

    from zarr.core.array_spec import ArraySpec
    from zarr.core.buffer import Buffer, NDBuffer
    from zarr.core.chunk_grids import ChunkGrid
    from zarr.core.common import JSON
    from zarr.dtype import ZDType

__all__ = ["H264", "DeltaZstd", "JpegXL"]
__version__ = "0.1.0"


@dataclass(frozen=True)
class _FrameCodec(ArrayBytesCodec):
    """uint8 frames (T, H, W[, 3]) <-> bytes; subclasses give encode_frames / decode_frames."""

    is_fixed_size = False
    codec_name: ClassVar[str] = ""
    min_ndim: ClassVar[int] = 3  # (T, H, W) grey or (T, H, W, 3) RGB

    def encode_frames(self, frames: np.ndarray) -> bytes:
        raise NotImplementedError

    def decode_frames(self, data: bytes, shape: tuple[int, ...]) -> np.ndarray:
        raise NotImplementedError

    @classmethod
    def _config(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, data: dict[str, JSON]) -> Self:
        _, config = parse_named_configuration(data, cls.codec_name, require_configuration=False)
        unknown = sorted(set(config or {}) - set(cls._config()))
        if unknown:
            raise ValueError(f"{cls.codec_name}: unknown configuration key {unknown[0]!r}")
        return cls(**(config or {}))

    def to_dict(self) -> dict[str, JSON]:
        config = {k: getattr(self, k) for k in self._config() if getattr(self, k) is not None}
        return {"name": self.codec_name, "configuration": config}

    def validate(
        self, *, shape: tuple[int, ...], dtype: ZDType[Any, Any], chunk_grid: ChunkGrid
    ) -> None:
        rgb = len(shape) == 4 and shape[-1] == 3
        if dtype.to_native_dtype() != np.uint8 or not (rgb or len(shape) == self.min_ndim):
            raise ValueError(
                f"{self.codec_name} stores uint8 frames (T, H, W, 3); got {dtype} {shape}"
            )

    def compute_encoded_size(self, input_byte_length: int, chunk_spec: ArraySpec) -> int:
        raise NotImplementedError  # variable size

    def _decode_sync(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        frames = self.decode_frames(chunk_bytes.to_bytes(), tuple(chunk_spec.shape))
        return chunk_spec.prototype.nd_buffer.from_numpy_array(frames)

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> NDBuffer:
        return await asyncio.to_thread(self._decode_sync, chunk_bytes, chunk_spec)

    def _encode_sync(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer:
        data = self.encode_frames(np.ascontiguousarray(chunk_array.as_numpy_array()))
        return chunk_spec.prototype.buffer.from_bytes(data)

    async def _encode_single(self, chunk_array: NDBuffer, chunk_spec: ArraySpec) -> Buffer:
        return await asyncio.to_thread(self._encode_sync, chunk_array, chunk_spec)


@dataclass(frozen=True)
class JpegXL(_FrameCodec):
    """JPEG-XL via imagecodecs: `lossless` (default), or lossy at butteraugli `distance`."""

    codec_name: ClassVar[str] = "imagecodecs_jpegxl"
    lossless: bool | None = True
    effort: int | None = 1  # 1 (fastest) .. 9; lossless effort 1 is libjxl's fast path
    distance: float | None = None  # lossy only: 0 (visually lossless) .. 25

    def encode_frames(self, frames: np.ndarray) -> bytes:
        import imagecodecs

        image = frames[0] if frames.shape[0] == 1 else frames  # several frames: multi-frame
        effort = self.effort
        while True:
            data = bytes(
                imagecodecs.jpegxl_encode(
                    image,
                    lossless=self.lossless,
                    effort=effort,
                    distance=self.distance,
                    numthreads=1,
                )
            )
            # libjxl's lossless fast path (effort 1) changes a pixel of some frames (seen on
            # small noisy ones: 3 of 600 random 1-40 px frames, none of 2,768 real 84 px ones),
            # so a lossless chunk is decoded and compared; a mismatch is encoded again with
            # more effort (2 had no mismatch in 2,000), never stored as it is.
            if not self.lossless or np.array_equal(self.decode_frames(data, frames.shape), frames):
                return data
            if effort is not None and effort >= 9:
                raise ValueError("JPEG-XL: a lossless encoding did not decode to the frames")
            effort = 2 if effort is None else effort + 1

    def decode_frames(self, data: bytes, shape: tuple[int, ...]) -> np.ndarray:
        import imagecodecs

        return np.asarray(imagecodecs.jpegxl_decode(data, numthreads=1)).reshape(shape)


@dataclass(frozen=True)
class H264(_FrameCodec):
    """T frames as one H.264 stream: libx264 in RGB, constant rate factor `crf` (0 lossless)."""

    codec_name: ClassVar[str] = "s2_h264"
    min_ndim: ClassVar[int] = 4  # RGB only
    crf: int = 14  # 0 .. 51, lower is better
    preset: str = "veryfast"  # x264 speed preset
    tune: str | None = "film"  # x264 tuning

    def encode_frames(self, frames: np.ndarray) -> bytes:
        import av

        t, h, w, _ = frames.shape
        enc = av.CodecContext.create("libx264rgb", "w")
        enc.width, enc.height, enc.pix_fmt = w, h, "rgb24"
        enc.time_base = fractions.Fraction(1, 30)  # timing is not stored: any rate
        enc.gop_size, enc.max_b_frames, enc.thread_count = t, 0, 1
        opts = {"crf": str(self.crf), "preset": self.preset, "threads": "1"}
        enc.options = {**opts, "tune": self.tune} if self.tune else opts
        packets = []
        for frame in frames:
            packets += enc.encode(av.VideoFrame.from_ndarray(frame, format="rgb24"))
        packets += enc.encode(None)
        return b"".join(bytes(p) for p in packets)

    def decode_frames(self, data: bytes, shape: tuple[int, ...]) -> np.ndarray:
        import av

        dec = av.CodecContext.create("h264", "r")
        dec.thread_count = 1
        out = np.empty(shape, np.uint8)
        n = 0
        for packet in [*dec.parse(data), *dec.parse(None), None]:
            for frame in dec.decode(packet):
                if n < len(out):
                    out[n] = frame.to_ndarray(format="rgb24")
                n += 1
        if n != shape[0]:
            raise ValueError(f"s2_h264: chunk holds {n} frames; its shape says {shape[0]}")
        return out


@dataclass(frozen=True)
class DeltaZstd(_FrameCodec):
    """T frames as zstd of (first frame, then each frame minus the one before, modulo 256)."""

    codec_name: ClassVar[str] = "s2_delta_zstd"
    level: int = 3  # zstd level

    def encode_frames(self, frames: np.ndarray) -> bytes:
        import numcodecs

        delta = frames.copy()
        np.subtract(frames[1:], frames[:-1], out=delta[1:])  # uint8: wraps modulo 256
        return bytes(numcodecs.Zstd(level=self.level).encode(delta))

    def decode_frames(self, data: bytes, shape: tuple[int, ...]) -> np.ndarray:
        import numcodecs

        raw = numcodecs.Zstd().decode(data)
        if len(raw) != int(np.prod(shape)):
            raise ValueError(f"s2_delta_zstd: chunk holds {len(raw)} bytes; its shape says {shape}")
        frames = np.frombuffer(raw, dtype=np.uint8).reshape(shape).copy()
        for i in range(1, len(frames)):  # in place, frame by frame: ~20x faster than np.cumsum
            np.add(frames[i - 1], frames[i], out=frames[i])
        return frames


def _register() -> None:
    """Register the codecs in this process too: a store may name one the installed entry points
    do not list yet (an editable install made before the codec was added)."""
    from zarr.registry import register_codec

    for cls in (JpegXL, H264, DeltaZstd):  # idempotent: keyed by the class's qualified name
        register_codec(cls.codec_name, cls)


_register()
