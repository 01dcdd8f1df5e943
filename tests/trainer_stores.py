"""Variant stores for the trainer's tests, built through the real library with tiny models.

Laid out as a project is (data/raw, data/imported, data/features, data/datasets, weights), with
paths relative to the root, so the tree can be copied into a DVC repository and the stores'
recorded input paths stay valid there. Built once per test session, whichever module asks.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import torch

from pipeline.config import (
    DepthConfig,
    Hdf5SourceConfig,
    ModelsConfig,
    Params,
    SegmentConfig,
    VariantConfig,
)
from pipeline.execution import LocalExecutor
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources import import_source
from pipeline.stages.chain import build_variant

CAMERA = "robot0_eye_in_hand_image"
VARIANTS = {
    "rice": ("scoop_rice", "rice. bowl.", 4),
    "cereal": ("scoop_cereal", "cereal. bowl.", 2),
}
FRAMES = 12  # per episode
# Tiny models with a zero box threshold find boxes. Frames go through the models in pairs, on
# one thread: a policy's two-frame window starting at an even frame is then computed exactly
# as the dataset's frames were, which is when features match bit for bit (another thread count
# or batch composition moves some depth values by a float16 ulp).
SEGMENT = SegmentConfig(box_threshold=0.0, max_detections=4, batch_size=2)
DEPTH = DepthConfig(batch_size=2)


@dataclass(frozen=True)
class Stores:
    root: Path

    def dataset(self, variant: str) -> Path:
        return self.root / "data" / "datasets" / f"{variant}.zarr"

    def imported(self, variant: str) -> Path:
        return self.root / "data" / "imported" / f"{VARIANTS[variant][0]}.zarr"

    @property
    def models(self) -> ModelsConfig:
        return ModelsConfig(dir=str(self.root / "weights"))


def build(root: Path, tiny: Path) -> Stores:
    """sample HDF5 -> import -> depth -> masks -> dataset, for rice (4 demos) and cereal (2)."""
    shutil.copytree(tiny, root / "weights")
    variants = {v: VariantConfig(source, prompt) for v, (source, prompt, _) in VARIANTS.items()}
    params = Params(
        models=ModelsConfig(dir="weights"), depth=DEPTH, segment=SEGMENT, variants=variants
    )
    cwd, threads = os.getcwd(), torch.get_num_threads()
    os.chdir(root)
    torch.set_num_threads(1)  # the thread count the trainer's tests run at
    try:
        for variant, (source, _, demos) in VARIANTS.items():
            raw = Path("data/raw") / f"{source}.hdf5"
            write_sample_hdf5(raw, instance=variant, demos=demos, seed=7, frames=FRAMES)
            imported = Path("data/imported") / f"{source}.zarr"
            imported.parent.mkdir(parents=True, exist_ok=True)
            import_source(Hdf5SourceConfig("hdf5", str(raw), cameras=[CAMERA]), imported)
            depth = Path("data/features") / source / "depth.zarr"
            mask = Path("data/features") / variant / "mask.zarr"
            dataset = Path("data/datasets") / f"{variant}.zarr"
            for p in (depth, mask, dataset):
                p.parent.mkdir(parents=True, exist_ok=True)
            build_variant(params, variant, imported, depth, mask, dataset, executor=LocalExecutor())
    finally:
        os.chdir(cwd)
        torch.set_num_threads(threads)
    return Stores(root)


_BUILT: dict[str, Stores] = {}


def session_stores(base: Path, tiny: Path) -> Stores:
    """The session's stores under `base` (the session's temporary root), built on first use."""
    key = str(base)
    if key not in _BUILT:
        root = base / "trainer-stores"
        root.mkdir()
        _BUILT[key] = build(root, tiny)
    return _BUILT[key]
