"""How many episodes each model stage of a DVC project would compute now: the feature cache's
misses, counted with the stages' own key (`pipeline.stages.cache`), for `s2 variant list`.

The imported store a stage reads is the `--imported` path of its command in dvc.yaml (the
stage scripts' contract, `pipeline.stages.runner`), so the paths live in dvc.yaml alone.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path

from pipeline import config
from pipeline.errors import ConfigError, S2Error
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.stages import depth, segment


@dataclass(frozen=True)
class Pending:
    """`todo` of `total` episodes to compute, or `why` they cannot be counted."""

    stage: str
    todo: int | None = None
    total: int | None = None
    why: str = ""

    def text(self) -> str:
        if self.todo is None:
            return f"{self.stage}: {self.why}"
        return f"{self.stage}: {self.todo} of {self.total} episodes to compute"


def model_stage_inputs(root: Path) -> dict[str, Path]:
    """Each depth@ / segment@ stage of the DVC project at `root` -> the store it reads."""
    from dvc.repo import Repo

    out = {}
    with Repo(str(root)) as repo:
        for stage in repo.index.stages:
            name = str(getattr(stage, "name", ""))  # `addressing` is relative to the cwd
            if name.split("@")[0] not in ("depth", "segment") or not stage.cmd:
                continue
            args = shlex.split(stage.cmd if isinstance(stage.cmd, str) else stage.cmd[0])
            if "--imported" in args[:-1]:
                out[name] = Path(stage.wdir) / args[args.index("--imported") + 1]
    return out


def pending_episodes(params: config.Params, inputs: dict[str, Path]) -> dict[str, Pending]:
    """What each stage of `inputs` (`model_stage_inputs`) would compute with `params`; the
    weights are hashed once for all of them."""
    encoder = SpatialSemanticEncoder(params.models, params.segment, params.depth)
    out = {}
    for stage, imported in inputs.items():
        group, name = stage.split("@", 1)
        if not (imported / "zarr.json").is_file():
            out[stage] = Pending(stage, why="its imported store is not built yet")
            continue
        try:
            if group == "depth":
                todo, total = depth.pending(config.depth_stage(params), imported, encoder)
            else:
                cfg = config.segment_stage(params, name)
                todo, total = segment.pending(cfg, imported, encoder)
        except S2Error as exc:
            out[stage] = Pending(stage, why=f"unknown ({str(exc)[:160]})")
            continue
        out[stage] = Pending(stage, todo, total)
    return out


def named_keys(params: config.Params, inputs: dict[str, Path]) -> dict[str, set[str]]:
    """The feature cache keys the stages of `inputs` name now, per kind (`depth`, `mask`):
    what `s2 cache prune` keeps. A stage whose imported store is not built is a ConfigError
    (its keys are unknown, and pruning would drop what it is about to use)."""
    from pipeline.prompt import Prompt
    from pipeline.stages.cache import plan
    from pipeline.stages.common import select_cameras
    from pipeline.store import Store

    encoder = SpatialSemanticEncoder(params.models, params.segment, params.depth)
    out: dict[str, set[str]] = {"depth": set(), "mask": set()}
    for stage, imported in inputs.items():
        group, name = stage.split("@", 1)
        if not (imported / "zarr.json").is_file():
            raise ConfigError(
                f"{stage}: its imported store {imported} is not built, so the keys it will use "
                "are unknown; build it first (dvc repro) and prune then"
            )
        store = Store(imported, "imported")
        if group == "depth":
            dcfg = config.depth_stage(params)
            if dcfg.depth.method == "ground_truth":
                continue
            key = depth.depth_key(dcfg, encoder)
            cameras = select_cameras(store, None, "depth")
        else:
            scfg = config.segment_stage(params, name)
            if scfg.segment.method == "ground_truth":
                continue
            parsed = Prompt.parse(scfg.prompt, f"variants.{scfg.variant}.prompt")
            key = segment.segment_key(scfg, encoder, parsed)
            cameras = select_cameras(store, scfg.cameras, f"variants.{scfg.variant}.cameras")
        if key is not None:
            out[key.kind].update(plan(key, store, cameras, check=False).keys)
    return out
