"""How each array of a store is encoded: the one place that picks a codec, and the lossy rule.

`codec_for` turns the storage params (`config.StorageConfig`) and an array's kind, name, row shape
and dtype into an `ArrayCodec`: the zarr v3 metadata the array is created with, and the function
the writer encodes each inner chunk with. The writer builds shard files itself (store.py), so the
encoder must produce exactly what zarr decodes through that metadata: Blosc chunks are the bytes
of numcodecs' Blosc with the same settings, image chunks the bytes of the registered zarr codec's
own `encode_frames` (s2_zarr_codecs).

`images: auto` (the default) chooses among `AUTO_CANDIDATES` by measuring: `choose` encodes a
bounded sample of the source's own frames (the first frames the writer is given, `SAMPLE_*`)
with each candidate and keeps the smallest by bytes; no timing enters the decision, so the same
frames and params always give the same choice. The budgets (docs/storage.md; benchmarks/storage.py
measures them) are properties of the candidates, measured once: each encodes at least as fast
as JPEG-XL effort 1 (the former default), and one that reads over the read budget (SLOW_READ)
must save a third of the bytes to be chosen. `h264-lossless` is smaller still on some cameras
but decodes a window ~10x slower than an uncompressed store, so it is a fixed choice only.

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
DELTA_ZSTD_LEVEL = 9  # 3: ~10% larger on real frames, ~5x faster; 9 encodes as fast as JPEG-XL e1
DELTA_ZSTD_CHUNK = 32  # ~25% smaller than 16 on robomimic; a 16-frame window decodes <= 64 frames
# What `auto` measures, in order (a tie goes to the earlier): (codec, frames per chunk). Chunks
# stop at 32 frames: a random 16-frame window then decodes at most 2 chunks, 47 frames on
# average (64-frame chunks: 79 for ~15% fewer bytes). delta-zstd at 16 frames is left out: on
# every source measured it was larger than at 32 (up to 30%), and its sample costs import time.
AUTO_CANDIDATES: tuple[tuple[ImageCodec, int], ...] = (
    ("jpegxl", 1),
    ("zstd", schema.WINDOW_FRAMES),
    ("delta-zstd", DELTA_ZSTD_CHUNK),
)
JPEGXL_EVERY = 4  # per-frame JPEG-XL is sized on every 4th sample frame, times 4 (unbiased)
# The read budget: a random 16-frame window reads in <= 2x an uncompressed store of the same
# chunking. zstd and delta-zstd keep it; JPEG-XL decodes 5x (84 px) to 60x (1280x960) slower,
# so `auto` takes it only where it saves a third of the bytes or more (SLOW_READ_SAVING): single
# photos, with nothing in common from frame to frame, where bytes are all that matter.
SLOW_READ: frozenset[str] = frozenset({"jpegxl"})
SLOW_READ_SAVING = 2 / 3  # a slow-read candidate must store in <= this x the best other
SAMPLE_FRAMES = 64  # frames measured, at most: two 32-frame windows of the span below
SAMPLE_BYTES = 16 * 2**20  # measured bytes, at most (4 frames of 1280x960)
SPAN_FRAMES = 512  # the sample's windows are spread over the first frames, at most these many,
SPAN_BYTES = 64 * 2**20  # these many bytes,
SPAN_EPISODES = 3  # and these many episodes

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
    auto: dict[str, Any] | None = None  # chosen by `images: auto`: what `choose` measured
    # The stored size of a chunk without writing it, where that is cheaper than `encode`.
    size: Callable[[np.ndarray], int] | None = None

    @property
    def lossy(self) -> bool:
        return self.name in LOSSY

    def record(self, layout: schema.Layout) -> dict[str, Any]:
        """What the store's `storage` attribute says of an array stored this way."""
        rec = {"codec": self.name, "lossy": self.lossy, "chunk_rows": layout.chunk_rows}
        return rec if self.auto is None else {**rec, "auto": self.auto}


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


def _checked(codec: Any) -> Callable[[np.ndarray], bytes]:
    """`codec.encode_frames`, refusing a chunk that does not decode to its frames."""

    def encode(frames: np.ndarray) -> bytes:
        data: bytes = codec.encode_frames(frames)
        if not np.array_equal(codec.decode_frames(data, frames.shape), frames):
            raise ValueError(f"{codec.codec_name}: a lossless chunk did not decode to its frames")
        return data

    return encode


def _jxl_size(codec: Any) -> Callable[[np.ndarray], int]:
    """JPEG-XL's size without the lossless check (decoding each frame again doubles the cost;
    a frame that fails the check is encoded again at most a few bytes larger)."""

    def size(frames: np.ndarray) -> int:
        import imagecodecs

        image = frames[0] if frames.shape[0] == 1 else frames
        return len(
            imagecodecs.jpegxl_encode(
                image, lossless=codec.lossless, effort=codec.effort, numthreads=1
            )
        )

    return size


def _frames(name: ImageCodec, storage: StorageConfig) -> ArrayCodec:
    from s2_zarr_codecs import H264, DeltaZstd, JpegXL

    if name == "delta-zstd":
        delta = DeltaZstd(level=DELTA_ZSTD_LEVEL)
        chunk = storage.chunk_frames or DELTA_ZSTD_CHUNK
        return ArrayCodec(name, delta, (), delta.encode_frames, chunk)
    if name == "h264-lossless":  # libx264rgb at qp 0: exact in principle, checked as written
        video = H264(crf=0, tune=None)
        chunk = storage.chunk_frames or schema.WINDOW_FRAMES
        return ArrayCodec(name, video, (), _checked(video), chunk)
    if name == "jpegxl":
        # No prediction between frames: a multi-frame chunk encodes ~5x slower, decodes no
        # faster and is only ~6% smaller (benchmarks/storage.py), so one frame a chunk.
        jxl = JpegXL()
        chunk = storage.chunk_frames or 1
        return ArrayCodec(name, jxl, (), jxl.encode_frames, chunk, size=_jxl_size(jxl))
    # h264 codes a chunk as one group of pictures, predicted frame to frame: a window's worth.
    video = H264(crf=storage.crf)
    chunk = storage.chunk_frames or schema.WINDOW_FRAMES
    return ArrayCodec(name, video, (), video.encode_frames, chunk)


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
    if storage.images == "auto":
        raise ValueError("images: auto is chosen on frames: call codecs.choose")
    if storage.images in ("lz4", "zstd"):
        codec = blosc(dtype, "lz4" if storage.images == "lz4" else "zstd")
        return dataclasses.replace(codec, chunk_rows=storage.chunk_frames)
    return _frames(storage.images, storage)


def layout(codec: ArrayCodec, row_shape: tuple[int, ...], dtype: np.dtype) -> schema.Layout:
    """The array's chunks and shards: the schema's rule, unless the codec fixes the chunk."""
    return schema.layout_for(row_shape, dtype, codec.chunk_rows)


def is_auto(
    kind: str, name: str, row_shape: tuple[int, ...], dtype: np.dtype, storage: StorageConfig
) -> bool:
    """Whether array `name`'s codec is chosen on its frames (`choose`) rather than named."""
    return storage.images == "auto" and schema.is_camera_array(kind, name, row_shape, dtype)


def sample_of(frames: np.ndarray) -> np.ndarray:
    """What `choose` measures of `frames` (the first frames of the array, at most the span):
    up to SAMPLE_FRAMES frames and SAMPLE_BYTES, as two windows, at the start and the middle
    (a recording's first frames are often its stillest), each a multiple of 16 frames long."""
    row = max(1, frames[0].nbytes if len(frames) else 1)
    n = max(1, min(len(frames), SAMPLE_FRAMES, SAMPLE_BYTES // row))
    if n >= len(frames):
        return frames
    half = n // 2
    if half < schema.WINDOW_FRAMES:  # big frames: one run from the start
        return frames[:n]
    mid = max(half, len(frames) // 2)
    return np.concatenate([frames[:half], frames[mid : mid + n - half]])


def candidate_bytes(codec: ArrayCodec, chunk_rows: int, sample: np.ndarray) -> int:
    """The bytes `codec` stores `sample` in, split as the writer splits an array into chunks
    (each 32-frame window of the sample is chunked on its own, padding a short last chunk).
    One frame a chunk: every JPEGXL_EVERY-th frame is encoded, and the sum scaled up."""
    if chunk_rows == 1 and len(sample) >= JPEGXL_EVERY:
        every = sample[::JPEGXL_EVERY]
        return round(_chunked_bytes(codec, 1, every) * len(sample) / len(every))
    return _chunked_bytes(codec, chunk_rows, sample)


def _chunked_bytes(codec: ArrayCodec, chunk_rows: int, sample: np.ndarray) -> int:
    total = 0
    window = max(DELTA_ZSTD_CHUNK, chunk_rows)
    for w in range(0, len(sample), window):
        part = sample[w : w + window]
        for start in range(0, len(part), chunk_rows):
            chunk = part[start : start + chunk_rows]
            if len(chunk) < chunk_rows:
                pad = np.zeros((chunk_rows - len(chunk), *chunk.shape[1:]), dtype=chunk.dtype)
                chunk = np.concatenate([chunk, pad])
            chunk = np.ascontiguousarray(chunk)
            total += codec.size(chunk) if codec.size else len(codec.encode(chunk))
    return total


def choose(
    kind: str, name: str, frames: np.ndarray, storage: StorageConfig | None = None
) -> ArrayCodec:
    """The `images: auto` codec of camera array `name`, measured on `frames` (its first rows,
    `SPAN_*`): each of AUTO_CANDIDATES encodes `sample_of(frames)`; the fewest bytes wins (ties:
    the earlier candidate), a SLOW_READ one only at <= SLOW_READ_SAVING x the bytes of the best
    other. `storage.chunk_frames`, when set, is every candidate's chunking.
    Deterministic: the same frames and params give the same choice and the same record."""
    storage = storage or StorageConfig()
    sample = sample_of(np.ascontiguousarray(frames))
    sizes: dict[str, int] = {}
    best: dict[bool, tuple[int, ArrayCodec]] = {}  # slow read? -> the smallest of its kind
    for images, rows in AUTO_CANDIDATES:
        chunk = storage.chunk_frames or rows
        label = f"{images}@{chunk}"
        if label in sizes:
            continue
        fixed = dataclasses.replace(storage, images=images, chunk_frames=chunk)
        codec = codec_for(kind, name, tuple(frames.shape[1:]), frames.dtype, fixed)
        sizes[label] = candidate_bytes(codec, chunk, sample)
        slow = images in SLOW_READ
        if slow not in best or sizes[label] < best[slow][0]:
            best[slow] = (sizes[label], codec)
    fast, slow_best = best.get(False), best.get(True)
    if fast is None or (slow_best is not None and slow_best[0] <= SLOW_READ_SAVING * fast[0]):
        assert slow_best is not None
        chosen = slow_best[1]
    else:
        chosen = fast[1]
    record = {
        "chosen": f"{chosen.name}@{chosen.chunk_rows}",
        "sample_frames": len(sample),
        "sample_raw_bytes": int(sample.nbytes),
        "candidates": sizes,
        "slow_read": sorted(k for k in sizes if k.split("@")[0] in SLOW_READ),
    }
    return dataclasses.replace(chosen, auto=record)
