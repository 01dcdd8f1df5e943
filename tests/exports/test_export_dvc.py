"""export@<name> in a real DVC repository: `dvc repro` builds a variant with ground-truth
features (no models) and its export; a second repro runs nothing; editing the export's section
re-runs the export alone. And a LeRobot dataset as a source, through the whole graph."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from pipeline.features.models.tiny import write_tiny_models
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.store import Store
from tests.conftest import REPO
from tests.dvc_repo import dvc, edit_params, make_dvc_repo, ran

pytestmark = pytest.mark.slow  # dvc repro in a real repository


def _params() -> dict[str, object]:
    """The project's params.yaml with one small source, ground-truth features, one export."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["sources"] = {"rice": {"kind": "hdf5", "path": "data/raw/rice.hdf5"}}
    params["variants"] = {"v": {"source": "rice", "prompt": "rice. bowl."}}
    params["depth"] = {**params["depth"], "method": "ground_truth"}
    params["segment"] = {**params["segment"], "method": "ground_truth"}
    params["ray"] = {**params["ray"], "enabled": False}
    params["cache"] = {"enabled": False, "dir": None}
    params["experiments"] = {}
    params["exports"] = {"v_rm": {"variant": "v", "to": "robomimic"}}
    return params


def test_export_stage_in_dvc(tmp_path: Path) -> None:
    repo = make_dvc_repo(tmp_path / "repo", yaml.safe_dump(_params()))
    write_sample_hdf5(
        repo / "data/raw/rice.hdf5", instance="rice", demos=2, seed=3, frames=6, size=32
    )
    for model in ("depth", "detector", "segmenter"):  # the stages' deps; ground truth needs none
        (repo / "weights" / model).mkdir(parents=True)
        (repo / "weights" / model / "README").write_text("not used by ground truth\n")
    res = dvc(repo, "repro", "export@v_rm")
    assert {"check", "import@rice", "depth@rice", "segment@v", "assemble@v", "export@v_rm"} <= ran(
        res
    )
    with h5py.File(repo / "data/exports/v_rm") as f:
        assert sorted(f["data"]) == ["demo_1", "demo_2"]
        assert "robot0_eye_in_hand_image" in f["data/demo_1/obs"]
        assert f["data/demo_1/obs/robot0_eye_in_hand_mask"].shape == (6, 32, 32, 1)
    assert ran(dvc(repo, "repro", "export@v_rm")) == set()
    edit_params(repo, {"exports.v_rm.rgb": False})
    assert ran(dvc(repo, "repro", "export@v_rm")) == {"check", "export@v_rm"}
    with h5py.File(repo / "data/exports/v_rm") as f:
        assert "robot0_eye_in_hand_image" not in f["data/demo_1/obs"]


def test_a_lerobot_dataset_through_dvc_repro(tmp_path: Path) -> None:
    """A dataset lerobot itself wrote, named in params.yaml as a `kind: lerobot` source:
    `dvc repro` imports it, computes depth and masks (tiny models) and assembles the variant,
    with no step done by hand; then the variant's robomimic export holds each camera's
    mask and depth beside its frames."""
    params = _params()
    params["sources"] = {"push": {"kind": "lerobot", "path": "data/raw/push"}}
    params["variants"] = {"v": {"source": "push", "prompt": "block."}}
    params["depth"] = {**params["depth"], "method": "models", "batch_size": 4}
    params["segment"] = {**params["segment"], "method": "models", "box_threshold": 0.0}
    repo = make_dvc_repo(tmp_path / "repo", yaml.safe_dump(params))
    shutil.copytree(REPO / "tests/data/lerobot_written", repo / "data/raw/push")
    write_tiny_models(repo / params["models"]["dir"])
    res = dvc(repo, "repro", "export@v_rm")
    assert {"import@push", "depth@push", "segment@v", "assemble@v", "export@v_rm"} <= ran(res)
    ds = Store(repo / "data/datasets/v.zarr")
    assert ds.n_frames == 12
    for cam in ("observation.images.front", "observation.image"):
        ss = ds.read(f"data/{cam}_spatial_semantic")
        assert ss.shape == (12, 2, 32, 32) and np.isfinite(ss).all()
    with h5py.File(repo / "data/exports/v_rm") as f:
        obs = f["data/demo_1/obs"]
        assert {"observation.images.front_mask", "observation.images.front_depth"} <= set(obs)
    assert ran(dvc(repo, "repro", "export@v_rm")) == set()
