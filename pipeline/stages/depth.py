"""depth@<source>: Depth-Anything-V2 over every frame of every camera -> a depth store.

One array per camera, `data/<camera>_depth` (T, H, W) float16 in [0, 1], normalised per frame
(the default: a deployed policy sees one frame at a time) or per episode; episode meta copied
from the imported store; provenance names the depth model with its weight hash (hashed once,
here in the driver, never in the workers).
"""

from __future__ import annotations

from pathlib import Path

from pipeline import config, schema
from pipeline.config import DepthStage, to_dict
from pipeline.execution import Executor
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.models.loading import absolute
from pipeline.stages import ground_truth
from pipeline.stages.cache import StageKey, stage_key, to_compute
from pipeline.stages.common import run_model_stage, select_cameras
from pipeline.stages.report import StageReport
from pipeline.stages.runner import Stage
from pipeline.stages.tasks import DepthTask, finish_depth
from pipeline.store import Store
from pipeline.store.outputs import check_output


def build_depth(
    cfg: DepthStage,
    imported: Path,
    out: Path,
    *,
    executor: Executor | None = None,
    force: bool = False,
    progress: bool = False,
) -> StageReport:
    """Write the depth store of the imported store `imported` at `out`."""
    if cfg.depth.method == "ground_truth":  # the source's own depth maps, no model
        return ground_truth.build_depth(cfg, imported, out, force=force, progress=progress)
    check_output(out, inputs=[imported], force=force)  # before any model loads
    store = Store(imported, "imported")
    cameras = select_cameras(store, None, "depth")
    encoder = SpatialSemanticEncoder(cfg.models, None, cfg.depth)
    models = encoder.provenance(("depth",))["models"]  # resolves: missing weights fail here
    task = DepthTask(str(imported.resolve()), tuple(cameras), absolute(cfg.models), cfg.depth)
    attrs = schema.provenance(
        params={"depth": to_dict(cfg.depth)},
        source=store.attrs.get(schema.ATTR_SOURCE, {}),
        inputs={"imported": store.record()},
        models=models,
        cameras=cameras,
    )
    return run_model_stage(
        stage=f"depth {imported.stem}",
        kind="depth",
        imported=store,
        out=out,
        task=task,
        ray=cfg.ray,
        executor=executor,
        attrs=attrs,
        key=depth_key(cfg, encoder),
        cameras=cameras,
        finish=finish_depth(cfg.depth),
        force=force,
        progress=progress,
    )


def depth_key(cfg: DepthStage, encoder: SpatialSemanticEncoder) -> StageKey | None:
    """What fixes a depth result besides its frames (`pipeline.stages.cache`)."""
    return stage_key(
        "depth",
        {"depth": to_dict(cfg.depth)},
        encoder,
        ("depth",),
        device=cfg.depth.device,
        ray=cfg.ray,
        cache=cfg.cache,
    )


def pending(
    cfg: DepthStage, imported: Path, encoder: SpatialSemanticEncoder | None = None
) -> tuple[int, int]:
    """(episodes to compute, episodes) of depth@ on `imported` now (`cache.to_compute`).
    `encoder`: one that has hashed the weights already (one hash for many stages)."""
    store = Store(imported, "imported")
    if cfg.depth.method == "ground_truth":
        return store.n_episodes, store.n_episodes
    key = depth_key(cfg, encoder or SpatialSemanticEncoder(cfg.models, None, cfg.depth))
    return to_compute(key, store, select_cameras(store, None, "depth"))


def _section(params: config.Params, source: str) -> DepthStage:
    config.source_stage(params, source)  # the source must exist; depth reads no key of it
    return config.depth_stage(params)


STAGE = Stage("depth", "source", _section, build_depth, inputs=("imported",))
