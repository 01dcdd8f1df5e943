"""Zarr schema, version 1: the only definer of the store layout.

The layout follows diffusion_policy's ReplayBuffer so existing tools read it: per-frame arrays
concatenated over time under `data/`, cumulative exclusive episode ends in `meta/episode_ends`.
Every store's root attributes carry `schema` (its kind), `schema_version` and provenance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SCHEMA_VERSION = 1
KINDS = ("imported", "depth", "mask", "dataset")

DATA = "data"
ACTION = "data/action"
EPISODE_ENDS = "meta/episode_ends"  # int64, cumulative, exclusive
EPISODE_NAME = "meta/episode_name"  # str: source demo or bag name
EPISODE_INSTRUCTION = "meta/episode_instruction"  # str: language instruction, "" where none
FILTER_PREFIX = "meta/filter/"  # meta/filter/<key>: int64 episode indices of a subset

# Arrays every store of a kind must have, beside meta/episode_ends.
REQUIRED_ARRAYS: dict[str, tuple[str, ...]] = {
    "imported": (ACTION,),
    "depth": ("data/depth",),
    "mask": ("data/mask",),
    "dataset": (ACTION,),
}

# Root attribute names.
ATTR_SCHEMA = "schema"
ATTR_VERSION = "schema_version"
ATTR_PRODUCER = "producer"  # {"name", "version"}
ATTR_PARAMS = "params"  # the exact params the producing step used
ATTR_SOURCE = "source"  # {"path", "sha256", ...}

# Shards hold whole chunks and are written whole, once; this bounds a writer's memory and keeps
# a store to a handful of files (DVC's cost grows with file count).
SHARD_BYTES = 32 * 2**20
MAX_SHARD_ROWS = 65536
VECTOR_CHUNK_ROWS = (
    1024  # low-dim rows per chunk: one frame a chunk would cost more index than data
)


@dataclass(frozen=True)
class Layout:
    """How one per-frame array is cut: rows per chunk and rows per shard."""

    chunk_rows: int
    shard_rows: int


def layout_for(row_shape: tuple[int, ...], dtype: np.dtype) -> Layout:
    """Images and maps (a row of 2+ dims) get one frame per chunk; vectors get row blocks."""
    row_bytes = max(1, math.prod(row_shape) * np.dtype(dtype).itemsize)
    chunk_rows = 1 if len(row_shape) >= 2 else VECTOR_CHUNK_ROWS
    chunks_per_shard = max(1, SHARD_BYTES // (row_bytes * chunk_rows))
    shard_rows = min(chunks_per_shard * chunk_rows, max(MAX_SHARD_ROWS, chunk_rows))
    return Layout(chunk_rows=chunk_rows, shard_rows=shard_rows)


def check_kind(kind: object, version: object) -> str | None:
    """Return why a store of this kind and version cannot be read, or None when it can."""
    if kind not in KINDS:
        return f"kind {kind!r} (expected one of {', '.join(KINDS)})"
    if version != SCHEMA_VERSION:
        return f"schema_version {version!r} (this s2-pipeline reads version {SCHEMA_VERSION})"
    return None
