"""The import stages in a real DVC repository: repro, no-op repro, granular invalidation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.samples.bags import write_sample_bags
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.store import Store
from tests.conftest import REPO, hdf5_source
from tests.dvc_repo import dvc, make_dvc_repo

pytestmark = pytest.mark.slow  # dvc repro in real repositories


@pytest.fixture(scope="module")
def dvc_repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh git + DVC repository holding the project's stage graph and small samples."""
    repo = make_dvc_repo(tmp_path_factory.mktemp("dvcrepo"), (REPO / "params.yaml").read_text())
    params = yaml.safe_load((repo / "params.yaml").read_text())
    for name, src in params["sources"].items():
        instance = "cereal" if "cereal" in name else "rice"
        if src["kind"] == "hdf5":
            write_sample_hdf5(repo / src["path"], instance=instance, demos=3, seed=1, frames=10)
        else:
            write_sample_bags(repo / src["path"], instance=instance, episodes=2, seed=1)
    return repo


def test_repro_imports_then_does_nothing(dvc_repo: Path, tmp_path: Path) -> None:
    res = dvc(dvc_repo, "repro", "import")
    assert "Running stage 'import@scoop_rice'" in res.stdout
    assert "Running stage 'import@scoop_cereal'" in res.stdout
    assert "Running stage 'import@scoop_bags'" in res.stdout
    bags = Store(dvc_repo / "data/imported/scoop_bags.zarr", kind="imported")
    assert bags.n_episodes == 2 and bags.episode_names == ["episode_0", "episode_1"]
    assert bags.array("robot0_eye_in_hand_image").shape[1:] == (128, 128, 3)
    assert bags.array("action").shape == (bags.n_frames, 6)
    store = Store(dvc_repo / "data/imported/scoop_rice.zarr", kind="imported")
    assert store.n_episodes == 3 and store.n_frames == 30
    # The stage's store equals a direct import of the same file with the same selection.
    ref = tmp_path / "ref.zarr"
    import_hdf5(
        hdf5_source(
            dvc_repo / "data/raw/scoop_rice.hdf5",
            cameras=["robot0_eye_in_hand_image", "robot0_agentview_left_image"],
        ),
        ref,
    )
    for key in ("robot0_eye_in_hand_image", "action", "robot0_eef_pos"):
        np.testing.assert_array_equal(store.array(key)[:], Store(ref).array(key)[:])
    assert store.attrs["params"]["cameras"] == [
        "robot0_eye_in_hand_image",
        "robot0_agentview_left_image",
    ]
    lock = (dvc_repo / "dvc.lock").read_text()
    again = dvc(dvc_repo, "repro", "import")
    assert "Running stage" not in again.stdout
    assert "up to date" in again.stdout
    assert (dvc_repo / "dvc.lock").read_text() == lock


def test_param_change_reruns_only_its_stage(dvc_repo: Path) -> None:
    dvc(dvc_repo, "repro", "import")
    params = yaml.safe_load((dvc_repo / "params.yaml").read_text())
    params["sources"]["scoop_cereal"]["filter_key"] = "valid"
    (dvc_repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    res = dvc(dvc_repo, "repro", "import")
    assert "Running stage 'import@scoop_cereal'" in res.stdout
    assert "Running stage 'import@scoop_rice'" not in res.stdout
    assert "Running stage 'import@scoop_bags'" not in res.stdout
    assert Store(dvc_repo / "data/imported/scoop_cereal.zarr").episode_names == ["demo_3"]


def test_stage_error_is_one_clear_line(dvc_repo: Path) -> None:
    params = yaml.safe_load((dvc_repo / "params.yaml").read_text())
    params["sources"]["scoop_rice"]["cameras"] = ["robot0_wrist_image"]
    (dvc_repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    res = dvc(dvc_repo, "repro", "import@scoop_rice", check=False)
    assert res.returncode != 0
    assert (
        "import@scoop_rice: error: data/raw/scoop_rice.hdf5: camera key 'robot0_wrist_image' "
        "is not in obs"
    ) in res.stderr
    assert "Traceback" not in res.stderr
    assert not (dvc_repo / "data/imported/scoop_rice.zarr").exists()
