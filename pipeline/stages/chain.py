"""One variant's derived stages in a row, as `dvc repro` runs them: depth@<source>,
segment@<variant>, assemble@<variant>.

For code that builds a dataset outside DVC (benchmarks, tests, a notebook). Each stage gets the
section of params its DVC stage gets (`pipeline.config.depth_stage`, `segment_stage`,
`assemble_stage`), so the dataset equals the one the pipeline builds from the same params.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.config import Params, assemble_stage, depth_stage, segment_stage
from pipeline.execution import Executor
from pipeline.stages.assemble import build_dataset
from pipeline.stages.depth import build_depth
from pipeline.stages.report import StageReport
from pipeline.stages.segment import build_masks


def build_variant(
    params: Params,
    variant: str,
    imported: Path,
    depth: Path,
    mask: Path,
    dataset: Path,
    *,
    executor: Executor | None = None,
    force: bool = False,
    origin: str = "params",
) -> list[StageReport]:
    """Depth of `imported` (the variant's source), masks with the variant's prompt, then the
    dataset; `executor` as the model stages take it (None: what `params.ray` says)."""
    segment, assemble = segment_stage(params, variant, origin), assemble_stage(params, variant)
    return [
        build_depth(depth_stage(params), imported, depth, executor=executor, force=force),
        build_masks(segment, imported, mask, executor=executor, force=force),
        build_dataset(assemble, imported, depth, mask, dataset, force=force),
    ]
