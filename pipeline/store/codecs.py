"""How each array of a store is encoded: the one place that picks a codec, and the lossy rule.

`codec_for` turns the storage params (`config.StorageConfig`) and an array's kind, name, row shape
and dtype into an `ArrayCodec`: the zarr v3 metadata the array is created with, and the function
the writer encodes each inner chunk with. The writer builds shard files itself (store.py), so the
encoder must produce exactly what zarr decodes through that metadata: Blosc chunks are the bytes
of numcodecs' Blosc with the same settings, image chunks the bytes of the registered zarr codec's
own `encode_frames` (s2_zarr_codecs).

Lossy coding is for camera frames only: whatever the params say, a depth map, a mask, an action,
a low-dim vector or any array of a derived store is stored losslessly (`schema.is_camera_array`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numcodecs
import numpy as np
from zarr.codecs import BloscCodec

from pipeline import schema
from pipeline.config import ImageCodec, StorageConfig

LOSSY: frozenset[str] = frozenset({"h264"})
_CLEVEL = {"lz4": 5, "zstd": 5}

Shuffle = Literal["noshuffle", "shuffle", "bitshuffle"]
_SHUFFLE = {
    "noshuffle": numcodecs.Blosc.NOSHUFFLE,
    "shuffle": numcodecs.Blosc.SHUFFLE,
    "bitshuffle": numcodecs.Blosc.BITSHUFFLE,
}


@dataclass(frozen=True)
class ArrayCodec:
    """How one array is stored: zarr's metadata for it, and the matching chunk encoder."""

    name: str  # lz4, zstd, jpegxl, h264
    serializer: Any  # zarr array-to-bytes codec, or "auto" (plain little-endian bytes)
    compressors: tuple[Any, ...]  # zarr bytes-to-bytes codecs
    encode: Callable[[np.ndarray], bytes]  # one inner chunk -> its stored bytes
    chunk_rows: int | None = None  # frames per chunk the codec needs (None: the layout's)

    @property
    def lossy(self) -> bool:
        return self.name in LOSSY

    def record(self, layout: schema.Layout) -> dict[str, Any]:
        """What the store's `storage` attribute says of an array stored this way."""
        return {"codec": self.name, "lossy": self.lossy, "chunk_rows": layout.chunk_rows}


def blosc(dtype: np.dtype, cname: Literal["lz4", "zstd"] = "lz4") -> ArrayCodec:
    """Blosc as zarr metadata and as the encoder that writes the bytes, with the same settings.

    lz4: byte shuffling for multi-byte types only (on uint8 images bitshuffle costs 2.5x speed
    for almost nothing). zstd: bit shuffling, whose high bit planes of camera frames compress.
    """
    dtype = np.dtype(dtype)
    shuffle: Shuffle = "noshuffle" if dtype.itemsize == 1 else "shuffle"
    if cname == "zstd":
        shuffle = "bitshuffle"
    clevel = _CLEVEL[cname]
    meta = BloscCodec(cname=cname, clevel=clevel, shuffle=shuffle, typesize=dtype.itemsize)
    code = numcodecs.Blosc(cname=cname, clevel=clevel, shuffle=_SHUFFLE[shuffle], blocksize=0)
    return ArrayCodec(cname, "auto", (meta,), lambda chunk: bytes(code.encode(chunk)))


def _frames(name: ImageCodec, storage: StorageConfig) -> ArrayCodec:
    from s2_zarr_codecs import H264, JpegXL

    codec: JpegXL | H264 = H264(crf=storage.crf) if name == "h264" else JpegXL()
    # h264 codes a chunk as one group of pictures, predicted frame to frame: a window's worth.
    # JPEG-XL has no prediction between frames: a multi-frame chunk encodes ~5x slower, decodes
    # no faster and is only ~6% smaller (benchmarks/storage.py), so one frame a chunk.
    chunk_rows = storage.chunk_frames or (schema.WINDOW_FRAMES if name == "h264" else 1)
    return ArrayCodec(name, codec, (), codec.encode_frames, chunk_rows)


def codec_for(
    kind: str,
    name: str,
    row_shape: tuple[int, ...],
    dtype: np.dtype,
    storage: StorageConfig | None = None,
) -> ArrayCodec:
    """The codec of array `name` (rows of `row_shape`, `dtype`) in a store of `kind`.

    `storage.images` applies to camera frames only; every other array is Blosc lz4. A lossy
    choice can only ever reach an array that `schema.is_camera_array` says is a camera's."""
    storage = storage or StorageConfig()
    dtype = np.dtype(dtype)
    if not schema.is_camera_array(kind, name, row_shape, dtype):
        return blosc(dtype)
    if storage.images in ("lz4", "zstd"):
        codec = blosc(dtype, "lz4" if storage.images == "lz4" else "zstd")
        return dataclasses.replace(codec, chunk_rows=storage.chunk_frames)
    return _frames(storage.images, storage)


def layout(codec: ArrayCodec, row_shape: tuple[int, ...], dtype: np.dtype) -> schema.Layout:
    """The array's chunks and shards: the schema's rule, unless the codec fixes the chunk."""
    return schema.layout_for(row_shape, dtype, codec.chunk_rows)
