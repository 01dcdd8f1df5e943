"""The closed-loop task (`trainer.sim`): recorded and closed-loop frames agree pixel for pixel,
a policy's closed-loop observations are its dataset's rows, the trainer runs on ground-truth
datasets, and batched rollouts are deterministic."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from pipeline import schema
from pipeline.config import ExperimentConfig, parse_params, parse_section
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.chain import build_variant
from pipeline.store import Store
from tests.conftest import hdf5_source
from trainer.data import load_experiment
from trainer.policy import S2Policy
from trainer.sim import Observer, ScoopEnv, instance_prompt, rollouts
from trainer.train import train

pytestmark = pytest.mark.slow  # trains policies for closed-loop rollouts

CAM = "robot0_agentview_left"
SIZE = 40  # the crop (36 px) gives ResNet-18 a 2x2 map: keypoints need 2x2 or more


@pytest.fixture(scope="module")
def gt_dataset(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Four expert demos of rice (episodes 0..3), one camera at 40 px, ground-truth features."""
    root = tmp_path_factory.mktemp("sim")
    write_sample_hdf5(root / "rice.hdf5", demos=4, seed=0, cameras=[CAM], size=SIZE)
    import_hdf5(hdf5_source(root / "rice.hdf5"), root / "rice.zarr")
    params = parse_params(
        {
            "sources": {"rice": {"kind": "hdf5", "path": "x"}},
            "variants": {"rice": {"source": "rice", "prompt": "rice. bowl."}},
            "depth": {"method": "ground_truth"},
            "segment": {"method": "ground_truth"},
        }
    )
    build_variant(params, "rice", *(root / f for f in ("rice.zarr", "d.zarr", "m.zarr", "ds.zarr")))
    return {"imported": root / "rice.zarr", "dataset": root / "ds.zarr", "root": root}


def test_recorded_and_closed_loop_frames_agree_pixel_for_pixel(gt_dataset: dict[str, Path]):
    store = Store(gt_dataset["imported"])
    for episode in (0, 3):
        rows = store.episode(
            episode,
            [
                f"{CAM}_image",
                f"{CAM}_depth",
                f"{CAM}_segmentation_class",
                "action",
                "robot0_eef_pos",
            ],
        )
        env = ScoopEnv([CAM], SIZE)
        frame = env.reset(episode, "rice")  # demo i of seed 0 is the expert's episode i
        for t, action in enumerate(rows["action"]):
            np.testing.assert_array_equal(frame.images[CAM], rows[f"{CAM}_image"][t])
            np.testing.assert_array_equal(frame.depth[CAM], rows[f"{CAM}_depth"][t, ..., 0])
            np.testing.assert_array_equal(
                frame.segmentation[CAM], rows[f"{CAM}_segmentation_class"][t, ..., 0]
            )
            np.testing.assert_array_equal(
                env.proprioception()["robot0_eef_pos"], rows["robot0_eef_pos"][t]
            )
            frame = env.step(action)
        assert env.success and env.in_target() > 0.5
    with pytest.raises(RuntimeError, match="call reset"):
        ScoopEnv().render()


def _policy(dataset: Path, out: Path, obs: list[str], steps: int = 2, **load: Any) -> S2Policy:
    torch.set_num_threads(1)
    cfg = parse_section(
        ExperimentConfig,
        {
            "variant": "rice",
            "obs": obs,
            "camera": f"{CAM}_image",
            "lowdim": ["robot0_eef_pos"],
            "steps": steps,
            "batch_size": 4,
            "warmup_steps": 1,
            "down_dims": [16, 32],
            "inference_steps": 2,
            "val_ratio": 0.25,
        },
        "test",
    )
    data = load_experiment(cfg, dataset=dataset, name="t")
    train(cfg, data, out, name="t")
    return S2Policy.load(out, **{"features": False, **load})


def test_observations_in_closed_loop_are_the_datasets_rows(
    gt_dataset: dict[str, Path], tmp_path: Path
) -> None:
    """The trainer runs on a ground-truth dataset as on a model-built one, and the simulator
    shows the policy what that dataset holds for the same step, bit for bit."""
    policy = _policy(gt_dataset["dataset"], tmp_path / "s2", ["mask", "depth"])
    ds = Store(gt_dataset["dataset"])
    z = ds.array(schema.spatial_semantic_key(f"{CAM}_image"))[ds.episode_slice(1)]
    actions = ds.array("action")[ds.episode_slice(1)]
    observe = Observer(policy, "rice")
    assert observe.prompt == "rice. bowl."
    env = ScoopEnv([CAM], SIZE)
    frame = env.reset(1, "rice")
    for t, action in enumerate(actions):
        got = observe(frame)
        assert got.dtype == np.float16
        np.testing.assert_array_equal(got, z[t])
        frame = env.step(action)
    depth_only = _policy(gt_dataset["dataset"], tmp_path / "d", ["depth"])
    env.reset(1, "rice")
    np.testing.assert_array_equal(Observer(depth_only, "rice")(env.render()), z[0, [1]])
    rgb = _policy(gt_dataset["dataset"], tmp_path / "rgb", ["rgb"])
    frame = env.reset(1, "rice")
    np.testing.assert_array_equal(Observer(rgb, "rice")(frame), frame.images[CAM])


def test_a_policy_on_model_built_features_sees_its_models_in_closed_loop(
    tiny: Path, tmp_path: Path
) -> None:
    """`--features models`: the dataset's masks and depth come from (tiny) Grounded-SAM2 and
    Depth-Anything-V2; in the simulator the policy's own models see the rendered frame, and
    the channels equal the dataset's rows bit for bit (one frame per batch, one thread)."""
    torch.set_num_threads(1)
    write_sample_hdf5(tmp_path / "rice.hdf5", demos=2, seed=0, frames=10, cameras=[CAM], size=SIZE)
    import_hdf5(hdf5_source(tmp_path / "rice.hdf5"), tmp_path / "rice.zarr")
    params = parse_params(
        {
            "models": {"dir": str(tiny)},
            "sources": {"rice": {"kind": "hdf5", "path": "x"}},
            "variants": {"rice": {"source": "rice", "prompt": "rice. bowl."}},
            "depth": {"batch_size": 1},
            "segment": {"box_threshold": 0.0, "max_detections": 2, "batch_size": 1},
            "ray": {"enabled": False, "threads_per_actor": 1},  # the thread count set above
        }
    )
    paths = [tmp_path / f for f in ("rice.zarr", "d.zarr", "m.zarr", "ds.zarr")]
    build_variant(params, "rice", *paths)
    ds = Store(paths[3])
    z = ds.array(schema.spatial_semantic_key(f"{CAM}_image"))[ds.episode_slice(1)]
    actions = ds.array("action")[ds.episode_slice(1)]
    assert z[:, 0].any() and z[:, 1].any()  # the tiny detector found boxes; depth varies
    models = params.models
    policy = _policy(paths[3], tmp_path / "s2", ["mask", "depth"], models=models, features=True)
    observe = Observer(policy, "cereal")
    assert observe.prompt == "cereal. bowl."
    observe = Observer(policy, "rice")
    env = ScoopEnv([CAM], SIZE)
    frame = env.reset(1, "rice")
    for t, action in enumerate(actions):
        np.testing.assert_array_equal(observe(frame), z[t])
        frame = env.step(action)
    results = rollouts(policy, "lentils", [7], size=SIZE, max_steps=8)
    assert results[0].steps == 8  # it ran on the models' features (a 2-step policy fails)
    blind = S2Policy.load(tmp_path / "s2", features=False)
    with pytest.raises(ValueError, match=r"model-built features: load it with its models"):
        Observer(blind, "rice")


def test_rollouts_are_batched_and_deterministic(
    gt_dataset: dict[str, Path], tmp_path: Path
) -> None:
    policy = _policy(gt_dataset["dataset"], tmp_path / "s2", ["mask", "depth"])
    seeds = [100, 101, 102]
    a = rollouts(policy, "cereal", seeds, size=SIZE, max_steps=20)
    b = rollouts(policy, "cereal", seeds, size=SIZE, max_steps=20)
    assert a == b and [r.seed for r in a] == seeds
    assert all(r.steps == 20 and not r.success for r in a)  # two training steps: no skill
    calls: list[int] = []
    act = policy.act

    def counting(images: torch.Tensor, lowdim: torch.Tensor) -> Any:
        calls.append(len(images))
        return act(images, lowdim)

    policy.act = counting  # type: ignore[method-assign]
    rollouts(policy, "rice", seeds, size=SIZE, max_steps=20)
    # Every call takes all three episodes; 20 steps at 8 actions a call: 3 calls.
    assert calls == [3, 3, 3]


def test_instance_prompt_names_each_instances_granules() -> None:
    assert instance_prompt("cereal", "rice. bowl.") == "cereal. bowl."
    assert instance_prompt("coffee", "rice. bowl.") == "coffee beans. bowl."
    assert instance_prompt("rice", "bowl. spoon.") == "bowl. spoon."
