"""segment@<variant>: Grounded-SAM2 with the variant's prompt over every frame -> a mask store.

Per camera: `data/<camera>_mask` (T, H, W) uint8 (z_f * 255, the pixel-wise max of the box
masks) and the detections behind it, padded to `segment.max_detections` (see
`schema.detection_keys`); `segment.per_class` adds one channel per prompt class. A frame with
no detection gets an all-zero mask, counted in the report, never an error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline import config, schema
from pipeline.config import SegmentStage, to_dict
from pipeline.execution import Executor, Result
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.models.grounded_sam2 import check_detector_prompt
from pipeline.features.models.loading import absolute
from pipeline.prompt import Prompt
from pipeline.stages import ground_truth
from pipeline.stages.cache import StageKey, stage_key, to_compute
from pipeline.stages.common import run_model_stage, select_cameras
from pipeline.stages.report import StageReport
from pipeline.stages.runner import Stage
from pipeline.stages.tasks import SegmentTask
from pipeline.store import Store
from pipeline.store.outputs import check_output


def _provenance(
    cfg: SegmentStage, store: Store, models: dict[str, Any], cameras: list[str], prompt: Prompt
) -> dict[str, Any]:
    return schema.provenance(
        params={
            "variant": cfg.variant,
            "prompt": cfg.prompt,
            "cameras": cfg.cameras,
            "segment": to_dict(cfg.segment),
        },
        source=store.attrs.get(schema.ATTR_SOURCE, {}),
        inputs={"imported": store.record()},
        models=models,
        cameras=cameras,
        variant=cfg.variant,
        prompt=prompt.text,
        classes=list(prompt.classes),
    )


def build_masks(
    cfg: SegmentStage,
    imported: Path,
    out: Path,
    *,
    executor: Executor | None = None,
    force: bool = False,
    progress: bool = False,
) -> StageReport:
    """Write the mask store of variant `cfg.variant` from the imported store `imported`."""
    if cfg.segment.method == "ground_truth":  # the source's own segmentation, no model
        return ground_truth.build_masks(cfg, imported, out, force=force, progress=progress)
    parsed = Prompt.parse(cfg.prompt, f"variants.{cfg.variant}.prompt")
    check_output(out, inputs=[imported], force=force)  # before any model loads
    store = Store(imported, "imported")
    cameras = select_cameras(store, cfg.cameras, f"variants.{cfg.variant}.cameras")
    encoder = SpatialSemanticEncoder(cfg.models, cfg.segment, None)
    models = encoder.provenance(("detector", "segmenter"))["models"]
    check_detector_prompt(encoder.resolved("detector"), parsed)  # before any worker starts
    task = SegmentTask(
        str(imported.resolve()), tuple(cameras), absolute(cfg.models), cfg.segment, parsed
    )
    attrs = _provenance(cfg, store, models, cameras, parsed)
    empty = dict.fromkeys(cameras, 0)  # frames without a detection, per camera
    attrs["frames_without_detection"] = empty

    def count(rows: Result) -> None:  # runs in the driver, before the commit
        for cam in cameras:
            empty[cam] += int((rows[schema.detection_keys(cam)["count"]] == 0).sum())

    report = run_model_stage(
        stage=f"segment {cfg.variant}",
        kind="mask",
        imported=store,
        out=out,
        task=task,
        ray=cfg.ray,
        executor=executor,
        attrs=attrs,
        key=segment_key(cfg, encoder, parsed),
        cameras=cameras,
        observe=count,
        force=force,
        progress=progress,
    )
    for cam, n in empty.items():
        report.counts[f"{cam} frames without detection"] = n
    return report


def segment_key(
    cfg: SegmentStage, encoder: SpatialSemanticEncoder, prompt: Prompt
) -> StageKey | None:
    """What fixes a mask result besides its frames (`pipeline.stages.cache`): not the
    variant's name, so two variants of one source and prompt share their entries."""
    params = {"segment": to_dict(cfg.segment), "prompt": prompt.text}
    return stage_key(
        "mask",
        params,
        encoder,
        ("detector", "segmenter"),
        device=cfg.segment.device,
        ray=cfg.ray,
        cache=cfg.cache,
    )


def pending(
    cfg: SegmentStage, imported: Path, encoder: SpatialSemanticEncoder | None = None
) -> tuple[int, int]:
    """(episodes to compute, episodes) of segment@ on `imported` now (`cache.to_compute`).
    `encoder`: one that has hashed the weights already (one hash for many stages)."""
    store = Store(imported, "imported")
    if cfg.segment.method == "ground_truth":
        return store.n_episodes, store.n_episodes
    parsed = Prompt.parse(cfg.prompt, f"variants.{cfg.variant}.prompt")
    encoder = encoder or SpatialSemanticEncoder(cfg.models, cfg.segment, None)
    key = segment_key(cfg, encoder, parsed)
    cameras = select_cameras(store, cfg.cameras, f"variants.{cfg.variant}.cameras")
    return to_compute(key, store, cameras)


STAGE = Stage("segment", "variant", config.segment_stage, build_masks, inputs=("imported",))
