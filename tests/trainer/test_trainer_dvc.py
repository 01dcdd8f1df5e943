"""train@ and evaluate@ in a real DVC repository: repro, metrics side by side, `dvc exp run -S`
re-running exactly the stages a key belongs to (`experiments.X.train.*`: train@X and
evaluate@X; `experiments.X.eval.*`: evaluate@X only), and a four-line experiment.

params.yaml is the repository's own, edited with ruamel's round trip as `dvc exp run -S` edits
it, so its anchors (rgb_rice's `train: {<<: *sample, ...}`) go through DVC as users write them.

The feature stages' outputs are built by the library (tests/trainer_stores.py) and recorded
with `dvc commit`, so only the trainer's stages run here."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pytest

from pipeline.config import load_params, nest_experiment, section_keys
from tests.conftest import REPO
from tests.dvc_repo import dvc as dvc_run
from tests.dvc_repo import make_dvc_repo, run
from tests.trainer.test_trainer import SMALL
from tests.trainer_stores import CAMERA, VARIANTS, Stores

pytestmark = pytest.mark.slow  # dvc repro of train@ and evaluate@

UPSTREAM = [
    *(f"import@{s}" for s, _, _ in VARIANTS.values()),
    *(f"depth@{s}" for s, _, _ in VARIANTS.values()),
    *(f"{stage}@{v}" for stage in ("segment", "assemble") for v in VARIANTS),
]


def dvc(repo: Path, *args: str) -> str:
    # Small models: one thread is steadier.
    return dvc_run(repo, *args, env={"OMP_NUM_THREADS": "1"}).stdout


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory, trainer_stores: Stores) -> Path:
    stores = trainer_stores
    from ruamel.yaml import YAML

    rt = YAML()  # round trip: keeps params.yaml's anchors and merge keys
    params = rt.load((REPO / "params.yaml").read_text())
    params["sources"] = {
        s: {"kind": "hdf5", "path": f"data/raw/{s}.hdf5", "cameras": [CAMERA]}
        for s, _, _ in VARIANTS.values()
    }
    params["variants"] = {v: {"source": s, "prompt": p} for v, (s, p, _) in VARIANTS.items()}
    params["segment"].update(box_threshold=0.0, max_detections=4, batch_size=4)
    params["depth"]["batch_size"] = 4
    small = nest_experiment({**SMALL, "steps": 3, "eval_windows": 8})
    params["experiments"]["s2_rice"]["train"].update(small["train"])  # the anchor rgb merges
    for exp in params["experiments"].values():
        exp["eval"].update(small["eval"])
    text = io.StringIO()
    rt.dump(params, text)
    repo = make_dvc_repo(tmp_path_factory.mktemp("trainrepo"), text.getvalue())
    shutil.copytree(stores.root / "data", repo / "data")
    shutil.copytree(stores.root / "weights", repo / "weights")
    exps = load_params(repo / "params.yaml").experiments
    assert exps["rgb_rice"].steps == 3 and exps["rgb_rice"].obs == ["rgb"]  # merged
    dvc(repo, "repro", "check")  # params.checked, which every stage depends on
    dvc(repo, "commit", "-f", *UPSTREAM)  # the stores as those stages would have built them
    return repo


def test_repro_trains_and_evaluates_then_exp_run_reruns_only_its_stages(repo: Path) -> None:
    out = dvc(repo, "repro")
    ran = {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage")}
    assert ran == {"train@s2_rice", "train@rgb_rice", "evaluate@s2_rice", "evaluate@rgb_rice"}
    for exp in ("s2_rice", "rgb_rice"):
        assert (repo / "models" / exp / "checkpoint.pt").is_file()
        assert json.loads((repo / "metrics" / exp / "train.json").read_text())["steps"] == 3
        metrics = json.loads((repo / "metrics" / exp / "eval.json").read_text())
        assert metrics["held_out"]["windows"] == 8 and metrics["cereal"]["episodes"] == 2
        assert (repo / "metrics" / exp / "eval_by_step" / "cereal.csv").is_file()
    shown = dvc(repo, "metrics", "show")
    header = shown.splitlines()[0].split()
    assert "held_out.mse" in header and "cereal.mse" in header
    for exp in ("s2_rice", "rgb_rice"):
        assert f"metrics/{exp}/eval.json" in shown and f"metrics/{exp}/train.json" in shown
    assert "up to date" in dvc(repo, "status") or "Data and pipelines are up to date" in dvc(
        repo, "status"
    )
    run(repo, "git", "add", "-A")
    run(repo, "git", "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "trained")
    out = dvc(
        repo,
        "exp",
        "run",
        "-S",
        "experiments.rgb_rice.train.steps=5",  # beside rgb_rice's `<<: *sample`: its own
        "-S",
        "experiments.s2_rice.eval.eval_windows=4",
    )
    ran = {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage")}
    # The edited params.yaml is checked first; s2_rice is not retrained.
    assert ran == {"check", "train@rgb_rice", "evaluate@rgb_rice", "evaluate@s2_rice"}
    assert json.loads((repo / "metrics/rgb_rice/train.json").read_text())["steps"] == 5
    assert json.loads((repo / "metrics/s2_rice/train.json").read_text())["steps"] == 3
    assert json.loads((repo / "metrics/s2_rice/eval.json").read_text())["cereal"]["windows"] == 4


FOUR_LINES = """\
  s2_seed1:
    variant: rice
    train: {<<: *sample, seed: 1}
    eval: {}
"""


def test_an_experiment_in_four_lines_runs_its_own_two_stages(repo: Path) -> None:
    """s2_rice but the seed, evaluated with the defaults (`eval: {}`: no transfer set)."""
    dvc(repo, "repro")  # whatever the test before left to do
    text = (repo / "params.yaml").read_text()
    assert text.rstrip().splitlines()[-1].startswith("    eval:")  # experiments come last
    (repo / "params.yaml").write_text(text + FOUR_LINES)
    out = dvc(repo, "repro")
    ran = {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage")}
    assert ran == {"check", "train@s2_seed1", "evaluate@s2_seed1"}
    from trainer.checkpoint import load_checkpoint

    a, b = (load_checkpoint(repo / "models" / e)["config"] for e in ("s2_rice", "s2_seed1"))
    assert {k for k in section_keys("train") if a[k] != b[k]} == {"seed"}
    assert (b["seed"], b["eval_on"], b["eval_windows"], b["inference_steps"]) == (1, [], 256, 16)
    metrics = json.loads((repo / "metrics/s2_seed1/eval.json").read_text())
    assert "held_out" in metrics and "cereal" not in metrics
    lock = (repo / "dvc.lock").read_text()
    assert "experiments.s2_seed1.eval: {}" in lock  # DVC tracks the empty dict
