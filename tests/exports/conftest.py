"""An assembled dataset to export (ground-truth features: no models, a few seconds), and the
anchors' own readers in their environments (scripts/export_envs.sh, built once; a test that
needs one is skipped, saying why, when it cannot be built here)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.config import AssembleStage, depth_stage, parse_params, segment_stage
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.assemble import build_dataset
from pipeline.stages.depth import build_depth
from pipeline.stages.segment import build_masks
from tests.conftest import REPO, hdf5_source

HERE = Path(__file__).parent
ENV_BUILD_S = 300  # a fresh machine builds both in about 45 s


def build_gt_dataset(root: Path, demos: int = 3, frames: int = 9, size: int = 48) -> Path:
    """sample HDF5 -> import -> ground-truth depth and masks -> dataset, under `root`."""
    params = parse_params(
        {
            "sources": {"s": {"kind": "hdf5", "path": "x.hdf5"}},
            "variants": {"v": {"source": "s", "prompt": "rice. bowl."}},
            "ray": {"enabled": False},
            "depth": {"method": "ground_truth"},
            "segment": {"method": "ground_truth"},
        }
    )
    write_sample_hdf5(
        root / "rice.hdf5", instance="rice", demos=demos, seed=4, frames=frames, size=size
    )
    import_hdf5(hdf5_source(root / "rice.hdf5"), root / "rice.zarr")
    build_depth(depth_stage(params), root / "rice.zarr", root / "depth.zarr")
    build_masks(segment_stage(params, "v"), root / "rice.zarr", root / "mask.zarr")
    cfg = AssembleStage("v", "rice. bowl.", None)
    build_dataset(
        cfg, root / "rice.zarr", root / "depth.zarr", root / "mask.zarr", root / "ds.zarr"
    )
    return root / "ds.zarr"


@pytest.fixture(scope="session")
def gt_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_gt_dataset(tmp_path_factory.mktemp("export-src"))


_ENVS: dict[str, str | None] = {}


def anchor_env(name: str) -> None:
    """Build the anchor environment `name` (zarr2, robomimic), or skip the test saying why."""
    if name not in _ENVS:
        env = {**os.environ, "S2_PYTHON": sys.executable}
        try:
            run = subprocess.run(
                [str(REPO / "scripts" / "export_envs.sh"), name],
                capture_output=True,
                text=True,
                timeout=ENV_BUILD_S,
                env=env,
            )
            _ENVS[name] = None if run.returncode == 0 else (run.stderr.strip() or "failed")[-300:]
        except subprocess.TimeoutExpired:
            _ENVS[name] = f"took over {ENV_BUILD_S} s"
    if _ENVS[name] is not None:
        pytest.skip(f"scripts/export_envs.sh {name} could not build it here: {_ENVS[name]}")


def read_with_zarr2(export: Path, out: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The export as diffusion_policy's ReplayBuffer loads it, in .venv-zarr2."""
    anchor_env("zarr2")
    run = subprocess.run(
        [
            str(REPO / ".venv-zarr2/bin/python"),
            str(HERE / "zarr2_replay_buffer.py"),
            str(export),
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    with np.load(out, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}, json.loads(run.stdout.strip().splitlines()[-1])


def read_with_robomimic(
    export: Path, out: Path, specs: list[str]
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The export as robomimic 0.3.0's SequenceDataset returns it."""
    anchor_env("robomimic")
    env = {**os.environ, "PYTHONPATH": str(REPO / ".venv-robomimic")}
    run = subprocess.run(
        [
            sys.executable,
            str(HERE / "robomimic_sequence_dataset.py"),
            str(export),
            str(out),
            *specs,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    with np.load(out, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}, json.loads(run.stdout.strip().splitlines()[-1])
