"""assemble@<variant>: one self-contained spatial-semantic dataset from the three stores.

`data/<camera>_spatial_semantic` (T, 2, H, W) float16: channel 0 the mask z_f, channel 1 the
depth z_d, both in [0, 1] (`schema.CHANNELS`); every low-dim array and the actions of the
imported store as they are; episode names, instructions and filter keys; per-episode
normalisation statistics of actions and low-dim (`pipeline.store.stats`); and the provenance of
every input (the recording's sha256, the prompt and thresholds, each model with its weight
hash). RGB stays in the imported store: the RGB baseline trains from there. A teammate can
train from this one store without the others.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline import config, schema
from pipeline.config import AssembleStage
from pipeline.errors import StoreError
from pipeline.features.channels import spatial_semantic
from pipeline.prompt import Prompt
from pipeline.stages.report import StageReport
from pipeline.stages.runner import Stage
from pipeline.store import Store, StoreWriter, stats
from pipeline.store.outputs import check_output


def _check_inputs(cfg: AssembleStage, src: Store, dep: Store, msk: Store) -> list[str]:
    """The depth and mask stores were computed from `src`, for this prompt, with depth for every
    camera the masks cover; the cameras, in the mask store's order."""
    for derived in (dep, msk):
        derived.check_input("imported", src)
    prompt = Prompt.parse(cfg.prompt, f"variants.{cfg.variant}.prompt").text
    if msk.attrs.get("prompt") != prompt:
        raise StoreError(
            f"{msk.path}: segmented with the prompt {msk.attrs.get('prompt')!r}, but variant "
            f"{cfg.variant} has {prompt!r}: rebuild it (dvc repro)"
        )
    cameras = list(msk.attrs.get(schema.ATTR_CAMERAS) or [])
    depth_cams = list(dep.attrs.get(schema.ATTR_CAMERAS) or [])
    if missing := [c for c in cameras if c not in depth_cams]:
        raise StoreError(f"{dep.path}: has no depth for camera {missing[0]} (it has {depth_cams})")
    return cameras


def _provenance(
    cfg: AssembleStage, src: Store, dep: Store, msk: Store, cameras: list[str], lowdim: list[str]
) -> dict[str, Any]:
    models = {**dep.attrs.get(schema.ATTR_MODELS, {}), **msk.attrs.get(schema.ATTR_MODELS, {})}
    return schema.provenance(
        params={"variant": cfg.variant, "prompt": cfg.prompt, "cameras": cfg.cameras},
        source=src.attrs.get(schema.ATTR_SOURCE, {}),
        inputs={"imported": src.record(), "depth": dep.record(), "mask": msk.record()},
        models=models,
        cameras=cameras,
        channels=list(schema.CHANNELS),
        lowdim=[k for k in lowdim if k != "action"],
        variant=cfg.variant,
        prompt=msk.attrs.get("prompt"),
        classes=msk.attrs.get("classes"),
        segment=(msk.attrs.get(schema.ATTR_PARAMS) or {}).get("segment"),
        depth=(dep.attrs.get(schema.ATTR_PARAMS) or {}).get("depth"),
    )


def build_dataset(
    cfg: AssembleStage,
    imported: Path,
    depth: Path,
    mask: Path,
    out: Path,
    *,
    force: bool = False,
    progress: bool = False,
) -> StageReport:
    """Write variant `cfg.variant`'s dataset from its imported, depth and mask stores."""
    check_output(out, inputs=[imported, depth, mask], force=force)
    src, dep, msk = Store(imported, "imported"), Store(depth, "depth"), Store(mask, "mask")
    cameras = _check_inputs(cfg, src, dep, msk)
    lowdim = src.vectors()  # actions and proprioception, not a simulator's per-frame maps
    per_episode: dict[str, list[dict[str, np.ndarray]]] = {k: [] for k in lowdim}
    bar = tqdm(
        total=src.n_frames, desc=f"assemble {cfg.variant}", unit="frame", disable=not progress
    )
    with StoreWriter(out, "dataset", force=force, inputs=[imported, depth, mask]) as writer:
        # Read in blocks of consecutive episodes (`Store.iter_episodes`): short episodes
        # read one by one would cost zarr's per-read time each.
        blocks = zip(
            src.iter_episodes(lowdim),
            msk.iter_episodes([schema.mask_key(c) for c in cameras]),
            dep.iter_episodes([schema.depth_key(c) for c in cameras]),
            strict=True,
        )
        for (_, rows), (_, m), (_, d) in blocks:
            episode = {
                schema.spatial_semantic_key(cam): spatial_semantic(
                    m[schema.mask_key(cam)], d[schema.depth_key(cam)]
                )
                for cam in cameras
            }
            for key in lowdim:
                episode[key] = rows[key]
                per_episode[key].append(stats.episode_stats(rows[key]))
            writer.write_episode(episode)
            bar.update(len(rows["action"]))
        bar.close()
        writer.copy_episode_meta(src)
        for key, eps in per_episode.items():
            for stat, values in stats.stack(eps).items():
                writer.set_meta(schema.stats_key(key, stat), values)
        attrs = _provenance(cfg, src, dep, msk, cameras, lowdim)
        writer.commit(attrs)
    smoke = bool(attrs.get(schema.ATTR_SMOKE))
    return StageReport(f"assemble {cfg.variant}", out, src.n_episodes, src.n_frames, smoke=smoke)


STAGE = Stage(
    "assemble",
    "variant",
    config.assemble_stage,
    build_dataset,
    inputs=("imported", "depth", "mask"),
)
