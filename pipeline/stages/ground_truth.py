"""depth@ and segment@ from ground truth (`depth.method` / `segment.method`: ground_truth).

A source that carries its own depth and segmentation (a simulator renders them: robosuite's
`<camera>_depth` and `<camera>_segmentation_<kind>` observations, the sample scene's) gets its
depth and mask stores from those arrays instead of from Depth-Anything-V2 and Grounded-SAM2
(`pipeline.features.ground_truth` does the per-frame work). The stores have exactly the layout of
the model-built ones (`schema.depth_key`, `mask_key`, `detection_keys`, `per_class_key`), so the
same assemble@ and trainer run on both; they are an upper bound for the models, and what makes
the category-transfer benchmark run without weights.

They never pass for model outputs: `models` is empty (no weights, no hashes), `smoke_models`
false, and `ground_truth: true`, `method: ground_truth` with the arrays and class ids used are
in their attributes; the params they record say `method: ground_truth`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tqdm import tqdm

from pipeline import schema
from pipeline.config import DepthStage, SegmentStage, to_dict
from pipeline.errors import StoreError
from pipeline.features.channels import stored_depth, stored_mask
from pipeline.features.ground_truth import GroundTruthEncoder, class_ids, recorded_class_names
from pipeline.prompt import Prompt
from pipeline.stages.common import select_cameras
from pipeline.stages.report import StageReport
from pipeline.store import Store, StoreWriter
from pipeline.store.outputs import check_output

METHOD = "ground_truth"
HOW = (
    "records it ({sim}) and an import that keeps it (a `lowdim` list must name it), or "
    "{key}: models"
)


def _env_args(store: Store) -> Any:
    source = store.attrs.get(schema.ATTR_SOURCE) or {}
    return source.get("env_args") if isinstance(source, dict) else None


def _check_map(store: Store, key: str, camera: str) -> None:
    """A ground-truth map must cover the camera's frames pixel for pixel."""
    got, frames = store.array(key).shape, store.array(camera).shape
    if len(got) not in (3, 4) or (len(got) == 4 and got[-1] != 1) or got[1:3] != frames[1:3]:
        raise StoreError(
            f"{store.path}: data/{key} is {tuple(got)}; the ground truth of camera {camera} "
            f"must be (T, {frames[1]}, {frames[2]}) or (T, {frames[1]}, {frames[2]}, 1)"
        )


def depth_array(store: Store, camera: str) -> str:
    """The imported store's ground-truth depth of `camera` (robomimic's `<camera>_depth`)."""
    key = schema.depth_key(camera)
    if key not in store.data_keys():
        raise StoreError(
            f"{store.path}: no ground-truth depth data/{key} for camera {camera}; "
            "depth.method: ground_truth needs a source that "
            + HOW.format(key="depth.method", sim="robosuite: camera_depths")
        )
    _check_map(store, key, camera)
    return key


def segmentation_array(store: Store, camera: str) -> tuple[str, str, dict[int, str]]:
    """(array, kind, id -> class name) of `camera`'s ground-truth segmentation: the first kind
    of `schema.SEGMENTATION_KINDS` the store has and whose class names its source records."""
    keys, unnamed = store.data_keys(), []
    for kind in schema.SEGMENTATION_KINDS:
        key = schema.segmentation_key(camera, kind)
        if key not in keys:
            continue
        names = recorded_class_names(_env_args(store), kind)
        if names:
            _check_map(store, key, camera)
            return key, kind, names
        unnamed.append(key)
    if unnamed:
        raise StoreError(
            f"{store.path}: has data/{unnamed[0]} but its source's env_args name no "
            f"{unnamed[0].rsplit('_', 1)[-1]!r} classes (env_args['{schema.SEGMENTATION_CLASSES}']"
            "[kind] = {id: name}, at the top level or in env_kwargs); add them to the "
            "recording, or use segment.method: models"
        )
    base = schema.camera_base(camera)
    raise StoreError(
        f"{store.path}: no ground-truth segmentation data/{base}_segmentation_<kind> for camera "
        f"{camera}; segment.method: ground_truth needs a source that "
        f"{HOW.format(key='segment.method', sim='robosuite: camera_segmentations')}"
    )


def _attrs(store: Store, params: dict[str, Any], cameras: list[str], **extra: Any) -> Any:
    return schema.provenance(
        params=params,
        source=store.attrs.get(schema.ATTR_SOURCE, {}),
        inputs={"imported": store.record()},
        models={},  # no model made these: no ids, no weights (smoke_models is then false)
        cameras=cameras,
        method=METHOD,
        **{schema.ATTR_GROUND_TRUTH: True},
        **extra,
    )


def build_depth(
    cfg: DepthStage, imported: Path, out: Path, *, force: bool = False, progress: bool = False
) -> StageReport:
    """The depth store of `imported` from its own depth maps, normalised as `depth.*` says."""
    check_output(out, inputs=[imported], force=force)
    store = Store(imported, "imported")
    cameras = select_cameras(store, None, "depth")
    keys = {cam: depth_array(store, cam) for cam in cameras}
    encoder = GroundTruthEncoder({}, None, cfg.depth)
    attrs = _attrs(
        store, {"depth": to_dict(cfg.depth)}, cameras, ground_truth_arrays=dict(keys.items())
    )
    stage = f"depth {imported.stem}"
    bar = tqdm(total=store.n_frames, desc=stage, unit="frame", disable=not progress)
    with StoreWriter(out, "depth", force=force) as writer:
        for _, ep in store.iter_episodes(list(dict.fromkeys(keys.values()))):
            writer.write_episode(
                {schema.depth_key(c): stored_depth(encoder.depth(ep[k])) for c, k in keys.items()}
            )
            bar.update(len(next(iter(ep.values()))))
        bar.close()
        writer.copy_episode_meta(store)
        writer.commit(attrs)
    return StageReport(stage, out, store.n_episodes, store.n_frames)


def build_masks(
    cfg: SegmentStage, imported: Path, out: Path, *, force: bool = False, progress: bool = False
) -> StageReport:
    """The mask store of variant `cfg.variant` from `imported`'s own segmentation: the prompt
    classes' pixels, fused by max, with one box per class present."""
    parsed = Prompt.parse(cfg.prompt, f"variants.{cfg.variant}.prompt")
    prompt, classes = parsed.text, list(parsed.classes)
    check_output(out, inputs=[imported], force=force)
    store = Store(imported, "imported")
    cameras = select_cameras(store, cfg.cameras, f"variants.{cfg.variant}.cameras")
    found = {cam: segmentation_array(store, cam) for cam in cameras}
    where = f"variants.{cfg.variant}.prompt ({prompt!r}) on {store.path}"
    encoders, used = {}, {}
    for cam, (key, kind, names) in found.items():
        ids = class_ids(names, classes, where)  # a class it does not have fails here
        encoders[cam] = GroundTruthEncoder(names, cfg.segment, None)
        used[cam] = {"array": key, "kind": kind, "ids": dict(zip(classes, ids, strict=True))}
    empty = dict.fromkeys(cameras, 0)
    attrs = _attrs(
        store,
        {
            "variant": cfg.variant,
            "prompt": cfg.prompt,
            "cameras": cfg.cameras,
            "segment": to_dict(cfg.segment),
        },
        cameras,
        variant=cfg.variant,
        prompt=prompt,
        classes=classes,
        frames_without_detection=empty,
        ground_truth_segmentation=used,
    )
    stage = f"segment {cfg.variant}"
    bar = tqdm(total=store.n_frames, desc=stage, unit="frame", disable=not progress)
    keys = list(dict.fromkeys(k for k, _, _ in found.values()))
    with StoreWriter(out, "mask", force=force) as writer:
        for _, ep in store.iter_episodes(keys):
            rows = {}
            for cam, (key, _, _) in found.items():
                res = encoders[cam].masks(ep[key], prompt, f"{store.path}: data/{key}")
                det = schema.detection_keys(cam)
                rows[schema.mask_key(cam)] = stored_mask(res.mask)
                rows[det["boxes"]], rows[det["scores"]] = res.boxes, res.scores
                rows[det["labels"]], rows[det["count"]] = res.labels, res.counts
                if res.per_class is not None:
                    rows[schema.per_class_key(cam)] = stored_mask(res.per_class)
                empty[cam] += res.frames_without_detection
            writer.write_episode(rows)
            bar.update(len(next(iter(ep.values()))))
        bar.close()
        writer.copy_episode_meta(store)
        writer.commit(attrs)
    report = StageReport(stage, out, store.n_episodes, store.n_frames)
    for cam, n in empty.items():
        report.counts[f"{cam} frames without detection"] = n
    return report
