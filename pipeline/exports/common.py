"""What every export shares: the dataset opened with the camera frames it was built from, one
episode at a time in the export's own layout, the report, and who may be replaced.

An assembled dataset holds the spatial-semantic channels, the low-dim arrays and the actions;
its RGB frames stay in the imported store it records (`inputs.imported`). An export carries
RGB too, since the trainers it feeds name a camera key beside the features: the imported
store is found as the trainer finds it (`Store.input_path`) and checked to be the one
recorded, or refused with the fix (`rgb=False` exports without it).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import __version__, schema
from pipeline.errors import StoreError
from pipeline.store import Store
from pipeline.store.outputs import PRODUCER

FORMAT_ATTR = "s2_export"  # the root attribute every export writes: what it is, and its origin


@dataclass
class ExportReport:
    """What an export wrote, for its one-line summary."""

    fmt: str
    out: Path
    episodes: int
    frames: int
    keys: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (
            f"{self.fmt}: {self.episodes} episodes, {self.frames} frames, "
            f"{len(self.keys)} keys ({', '.join(self.keys)})"
        )


@dataclass
class ExportSource:
    """A dataset to export, with its imported store when RGB is carried."""

    dataset: Store
    imported: Store | None
    cameras: list[str]  # the dataset's cameras (the imported store's RGB keys)
    lowdim: list[str]  # every vector array, `action` included, in the dataset's order

    @property
    def n_episodes(self) -> int:
        return self.dataset.n_episodes

    @property
    def n_frames(self) -> int:
        return self.dataset.n_frames

    def inputs(self) -> list[Path]:
        return [s.path for s in (self.dataset, self.imported) if s is not None]

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Episode `i` as the dataset holds it: spatial-semantic (T, 2, H, W) float16 per
        camera, RGB (T, H, W, 3) uint8 per camera when carried, the vectors."""
        keys = [schema.spatial_semantic_key(c) for c in self.cameras] + self.lowdim
        rows = self.dataset.episode(i, keys)
        if self.imported is not None:
            rows.update(self.imported.episode(i, self.cameras))
        return rows

    def episodes(self) -> Iterator[dict[str, np.ndarray]]:
        """Every episode in order, the next one read (decoded) on a thread while the caller
        writes this one: decoding the camera frames costs about what writing them does."""
        if self.n_episodes == 0:
            return
        with ThreadPoolExecutor(1, thread_name_prefix="s2-export-read") as pool:
            ahead: Future[dict[str, np.ndarray]] = pool.submit(self.episode, 0)
            try:
                for i in range(self.n_episodes):
                    rows = ahead.result()
                    if i + 1 < self.n_episodes:
                        ahead = pool.submit(self.episode, i + 1)
                    yield rows
            finally:
                ahead.cancel()

    def record(self) -> dict[str, Any]:
        """What the export says about where it came from (JSON)."""
        attrs = self.dataset.attrs
        return {
            "producer": {"name": PRODUCER, "version": __version__},
            "dataset": self.dataset.record(),
            "variant": attrs.get("variant"),
            "prompt": attrs.get("prompt"),
            "cameras": self.cameras,
            "channels": list(schema.CHANNELS),
            "rgb": self.imported is not None,
            "smoke_models": bool(attrs.get(schema.ATTR_SMOKE)),
        }


def open_dataset(
    dataset: str | Path, *, rgb: bool = True, rgb_optional: bool = True
) -> ExportSource:
    """The dataset at `dataset` and, with `rgb`, the imported store it records (checked to be
    that very store). `rgb_optional`: the format can go without RGB (`--no-rgb`)."""
    ds = Store(dataset, "dataset")
    cameras = [str(c) for c in ds.attrs.get(schema.ATTR_CAMERAS) or []]
    if not cameras:
        raise StoreError(f"{ds.path}: lists no cameras; rebuild it (dvc repro)")
    imported = None
    if rgb:
        record = (ds.attrs.get(schema.ATTR_INPUTS) or {}).get("imported") or {}
        found = ds.input_path("imported")
        if found is None:
            raise StoreError(
                f"{ds.path}: its RGB frames are in the imported store {record.get('path')}, "
                "which is not here; fetch it (dvc pull)"
                + (", or export without RGB (--no-rgb)" if rgb_optional else "")
            )
        imported = Store(found, "imported")
        ds.check_input("imported", imported, "rebuild the dataset (dvc repro)")
        have = imported.cameras()
        if missing := [c for c in cameras if c not in have]:
            raise StoreError(
                f"{imported.path}: has no camera {missing[0]} (it has {', '.join(have)}); "
                "rebuild the dataset (dvc repro)"
            )
    lowdim = ds.vectors()
    return ExportSource(ds, imported, cameras, lowdim)


def claim_kwargs(fmt: str, force: bool) -> dict[str, Any]:
    """The phrase for `check_output` of an export: `--force` replaces only an export of the
    same format that s2-pipeline wrote (`owned`)."""
    return {"force": force, "what": f"{fmt} export"}


def export_attr(fmt: str, src: ExportSource) -> dict[str, Any]:
    """The root attribute `FORMAT_ATTR`: the format and the record of the dataset."""
    return {"format": fmt, **src.record()}


def is_export_attr(value: Any, fmt: str) -> bool:
    """Does a stored `FORMAT_ATTR` value say s2-pipeline wrote a `fmt` export?"""
    if isinstance(value, (bytes, str)):
        try:
            value = json.loads(value)
        except ValueError:
            return False
    return (
        isinstance(value, dict)
        and value.get("format") == fmt
        and isinstance(value.get("producer"), dict)
        and value["producer"].get("name") == PRODUCER
    )


def episode_ends(src: ExportSource) -> np.ndarray:
    return np.asarray(src.dataset.episode_ends, dtype=np.int64)
