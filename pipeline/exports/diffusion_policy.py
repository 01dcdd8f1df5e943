"""`s2 export DATASET --to diffusion-policy OUT.zarr`: diffusion_policy's replay-buffer layout.

diffusion_policy's `ReplayBuffer.copy_from_path` opens a zarr-2 group (`zarr.open`, then
`zarr.copy_store` of `/meta` and of each `/data/<key>` into a `MemoryStore`, without
recompressing when the chunks and compressor are kept) and asserts that every `data/<key>`
has `meta/episode_ends[-1]` rows. So the export is zarr format 2, written here file by file
(the format is a JSON file per array and one file per chunk; zarr-python 3 can write it, at
twice the time: its metadata and per-chunk calls cost more than Blosc), with numcodecs'
Blosc as the compressor (their `'default'`: lz4, level 5, no shuffle), and:

- `data/<camera>_spatial_semantic` (T, H, W, 2) float16: channels last, as their image keys
  are (`np.moveaxis(x, -1, 1)` in their datasets), mask then depth, both in [0, 1] (no / 255);
  one frame a chunk, as their own image conversions chunk;
- `data/<camera>` (T, H, W, 3) uint8: the RGB frames of the imported store (unless `rgb` off);
- `data/<lowdim>` and `data/action` float32 as the dataset holds them;
- `meta/episode_ends` (E,) int64, uncompressed, as `create_empty_zarr` makes it.

Episode names, instructions, filter keys and the dataset's record go in the root attributes
(`s2_export`), not in `meta/`: `copy_from_store` reads every `meta/` array as an array, and
zarr 2 keeps strings only as Python objects through a codec of their own.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numcodecs
import numcodecs.abc
import numpy as np

from pipeline import schema
from pipeline.errors import StoreError
from pipeline.exports.common import (
    FORMAT_ATTR,
    ExportReport,
    ExportSource,
    episode_ends,
    export_attr,
    is_export_attr,
    open_dataset,
)
from pipeline.store.outputs import check_output, claim_output

FORMAT = "diffusion-policy"
VECTOR_CHUNK_ROWS = 4096  # low-dim rows per chunk; an image key has one frame a chunk


def compressor() -> numcodecs.Blosc:
    """diffusion_policy's `ReplayBuffer.resolve_compressor('default')`."""
    return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)


def is_export(path: Path) -> bool:
    """A diffusion-policy export s2-pipeline wrote: a zarr-2 group whose `.zattrs` say so."""
    try:
        attrs = json.loads((path / ".zattrs").read_bytes())
    except (OSError, ValueError):
        return False
    return isinstance(attrs, dict) and is_export_attr(attrs.get(FORMAT_ATTR), FORMAT)


class _Chunks:
    """One array's rows appended episode by episode and written as zarr-2 chunk files, each
    once and whole: the compressor's bytes under the names zarr 2 reads (`<i>.0.0.0`, the "."
    separator), as zarr itself writes them but without its per-chunk machinery, which cost
    more than the compression at a frame a chunk."""

    def __init__(self, folder: Path, row: tuple[int, ...], dtype: np.dtype, chunk_rows: int):
        self.folder, self.row, self.dtype, self.chunk_rows = folder, row, dtype, chunk_rows
        self.codec = compressor()
        self.suffix = ".0" * len(row)
        self.pending: list[np.ndarray] = []
        self.held = self.index = 0

    def append(self, rows: np.ndarray) -> None:
        self.pending.append(rows)
        self.held += len(rows)
        if self.held >= self.chunk_rows:
            self._write(self.held - self.held % self.chunk_rows)

    def _write(self, n: int) -> None:
        block = np.concatenate(self.pending) if len(self.pending) > 1 else self.pending[0]
        for start in range(0, n, self.chunk_rows):
            chunk = np.ascontiguousarray(block[start : start + self.chunk_rows], self.dtype)
            if len(chunk) < self.chunk_rows:  # zarr 2 chunks are whole: the last one padded
                pad = np.zeros((self.chunk_rows - len(chunk), *self.row), self.dtype)
                chunk = np.concatenate([chunk, pad])
            (self.folder / f"{self.index}{self.suffix}").write_bytes(self.codec.encode(chunk))
            self.index += 1
        rest = block[n:]
        self.pending = [rest] if len(rest) else []
        self.held -= n

    def close(self) -> None:
        if self.held:
            self._write(self.held)


def _layout(src: ExportSource) -> dict[str, tuple[tuple[int, ...], np.dtype, str]]:
    """Each data key: its row shape, dtype and where it comes from (`src.episode`'s key),
    from the arrays' metadata (nothing is read)."""
    out: dict[str, tuple[tuple[int, ...], np.dtype, str]] = {}
    for cam in src.cameras:
        key = schema.spatial_semantic_key(cam)
        arr = src.dataset.array(key)
        c, h, w = arr.shape[1:]
        out[key] = ((h, w, c), np.dtype(arr.dtype), key)
        if src.imported is not None:
            rgb = src.imported.array(cam)
            out[cam] = (tuple(rgb.shape[1:]), np.dtype(rgb.dtype), cam)
    for key in src.lowdim:
        arr = src.dataset.array(key)
        out[key] = (tuple(arr.shape[1:]), np.dtype(arr.dtype), key)
    return out


def _group(folder: Path, attrs: dict[str, Any] | None = None) -> None:
    """A zarr-2 group: `.zgroup`, and `.zattrs` when it has attributes."""
    folder.mkdir(exist_ok=True)
    (folder / ".zgroup").write_text(json.dumps({"zarr_format": 2}))
    if attrs:
        (folder / ".zattrs").write_text(json.dumps(attrs, indent=2, sort_keys=True))


def _array(
    folder: Path,
    shape: tuple[int, ...],
    chunks: tuple[int, ...],
    dtype: np.dtype,
    codec: numcodecs.abc.Codec | None,
) -> None:
    """A zarr-2 array's metadata (`.zarray`), as zarr 2 writes it: C order, no filters, fill
    value 0, chunk names joined by "." (the zarr-2 spec; the chunks are written apart)."""
    folder.mkdir()
    meta = {
        "zarr_format": 2,
        "shape": list(shape),
        "chunks": list(chunks),
        "dtype": np.dtype(dtype).str,
        "compressor": None if codec is None else codec.get_config(),
        "fill_value": 0.0 if np.dtype(dtype).kind == "f" else 0,
        "order": "C",
        "filters": None,
        "dimension_separator": ".",
    }
    (folder / ".zarray").write_text(json.dumps(meta, indent=4, sort_keys=True))


def _rows(key: str, rows: np.ndarray) -> np.ndarray:
    """A key's rows as the export stores them: spatial-semantic channels last."""
    if key.endswith("_spatial_semantic"):
        return np.ascontiguousarray(np.moveaxis(rows, 1, -1))
    return rows


def export_diffusion_policy(
    dataset: str | Path, out: str | Path, *, force: bool = False, rgb: bool = True
) -> ExportReport:
    """Write `dataset` as a diffusion_policy replay buffer (zarr 2) at `out`."""
    out = Path(out)
    check_output(
        out, inputs=[dataset], force=force, owned=is_export, what="diffusion-policy export"
    )
    src = open_dataset(dataset, rgb=rgb)
    if src.n_episodes == 0:
        raise StoreError(f"{src.dataset.path}: has no episodes; a replay buffer needs one")
    layout = _layout(src)
    with claim_output(
        out, inputs=src.inputs(), force=force, owned=is_export, what="diffusion-policy export"
    ) as claim:
        claim.tmp.mkdir()
        _group(claim.tmp, {FORMAT_ATTR: _attrs(src)})
        _group(claim.tmp / "data")
        chunks: dict[str, _Chunks] = {}
        for key, (row, dtype, _) in layout.items():
            rows = 1 if len(row) == 3 else min(VECTOR_CHUNK_ROWS, src.n_frames)
            folder = claim.tmp / "data" / key
            _array(folder, (src.n_frames, *row), (rows, *row), dtype, compressor())
            chunks[key] = _Chunks(folder, row, dtype, rows)
        for episode in src.episodes():
            for key, (_, _, name) in layout.items():
                chunks[key].append(_rows(key, episode[name]))
        for writer in chunks.values():
            writer.close()
        _group(claim.tmp / "meta")
        ends = episode_ends(src)
        _array(claim.tmp / "meta" / "episode_ends", ends.shape, ends.shape, ends.dtype, None)
        (claim.tmp / "meta" / "episode_ends" / "0").write_bytes(ends.tobytes())
        claim.commit()
    return ExportReport(FORMAT, out, src.n_episodes, src.n_frames, list(layout))


def _attrs(src: ExportSource) -> dict[str, Any]:
    ds = src.dataset
    return {
        **export_attr(FORMAT, src),
        "episode_name": ds.episode_names,
        "episode_instruction": ds.meta_strings(schema.EPISODE_INSTRUCTION),
        "filter": ds.filter_keys(),
        "image_keys": [k for k in _image_keys(src)],
        "lowdim_keys": [k for k in src.lowdim if k != "action"],
    }


def _image_keys(src: ExportSource) -> list[str]:
    keys = [schema.spatial_semantic_key(c) for c in src.cameras]
    return keys + (list(src.cameras) if src.imported is not None else [])
