"""trainer: training (overfitting, determinism, resume), checkpoints (round trip, refusals),
the four observation modes through training and evaluation, and S2Policy on raw frames."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from pipeline import schema
from pipeline.config import ExperimentConfig, ModelsConfig
from pipeline.errors import ConfigError
from pipeline.features.models.tiny import write_tiny_models
from pipeline.stages.runner import main
from pipeline.store import Store
from tests.agreement import assert_spatial_semantic_agrees
from tests.trainer_stores import CAMERA, Stores
from trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from trainer.data import load_eval_set, load_experiment
from trainer.evaluate import evaluate, evaluate_set
from trainer.model import ModelSpec
from trainer.policy import S2Policy
from trainer.stages.train import TRAIN_STAGE
from trainer.train import Trainer, train

SMALL = {
    "horizon": 8,
    "n_obs_steps": 2,
    "n_action_steps": 4,
    "batch_size": 8,
    "image_size": [40, 40],  # cropped to 35: a 2x2 feature map, the least keypoints can use
    "crop": 0.875,
    "down_dims": [16, 32],
    "n_groups": 4,
    "kernel_size": 3,
    "step_embed_dim": 16,
    "warmup_steps": 5,
    "lr": 1e-3,
    "steps": 4,
    "inference_steps": 8,
    "eval_windows": 12,
}


def small(obs: list[str], **change: Any) -> ExperimentConfig:
    return ExperimentConfig(variant="rice", obs=obs, eval_on=["cereal"], **{**SMALL, **change})  # type: ignore[arg-type]


pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.slow]  # trains policies


@pytest.fixture(scope="session")
def stores(trainer_stores: Stores) -> Stores:
    return trainer_stores


def weights(path: Path) -> dict[str, torch.Tensor]:
    state = load_checkpoint(path)
    return {**state["model"], **{f"ema{i}": t for i, t in enumerate(state["ema"]["shadow_params"])}}


def test_overfitting_a_few_episodes(stores: Stores, tmp_path: Path) -> None:
    """The loss falls at least 10x and sampled chunks approach the demonstrations."""
    cfg = small(
        ["mask", "depth"],
        steps=250,
        warmup_steps=10,
        lr=2e-3,
        batch_size=16,
        down_dims=[32, 64],
        n_groups=8,
    )
    data = load_experiment(cfg, dataset=stores.dataset("rice"))
    out = tmp_path / "model"
    train(cfg, data, out, until=1)
    early = S2Policy.load(out, features=False)
    report = train(cfg, data, out, resume=out / "checkpoint.pt", plot=tmp_path / "loss.csv")
    assert report.steps == 250
    first, last = report.log[0]["loss"], report.log[-1]["loss"]
    assert first / last >= 10, (first, last)
    late = S2Policy.load(out, features=False)
    before, _ = evaluate_set(early, data.train, max_windows=None)
    after, _ = evaluate_set(late, data.train, max_windows=None)
    assert after["mse"] < 0.3 * before["mse"], (before, after)
    rows = (tmp_path / "loss.csv").read_text().splitlines()
    assert rows[0] == "step,loss,val_loss,lr" and len(rows) == 1 + 50


def test_same_seed_same_weights_and_resume_continues_exactly(stores: Stores, tmp_path: Path):
    cfg = small(["mask"])
    data = load_experiment(cfg, dataset=stores.dataset("rice"))
    train(cfg, data, tmp_path / "a")
    train(cfg, data, tmp_path / "b", until=2)
    assert load_checkpoint(tmp_path / "b")["step"] == 2
    train(cfg, data, tmp_path / "b", resume=tmp_path / "b" / "checkpoint.pt")
    other = dataclasses.replace(cfg, seed=1)
    train(other, load_experiment(other, dataset=stores.dataset("rice")), tmp_path / "c")
    a, b, c = (weights(tmp_path / k / "checkpoint.pt") for k in "abc")
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    assert any(not torch.equal(a[k], c[k]) for k in a)
    with pytest.raises(CheckpointError, match=r"trained with other settings \(seed\)"):
        train(other, data, tmp_path / "d", resume=tmp_path / "a" / "checkpoint.pt")


@pytest.fixture(scope="module")
def trained(stores: Stores, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One short run per observation mode (S², mask, depth, RGB)."""
    out = tmp_path_factory.mktemp("modes")
    paths = {}
    for obs in (["mask", "depth"], ["mask"], ["depth"], ["rgb"]):
        cfg = small(obs)
        data = load_experiment(cfg, dataset=stores.dataset("rice"))
        name = "_".join(obs)
        train(cfg, data, out / name, name=name, metrics=out / f"{name}.json")
        paths[name] = out / name
    return paths


@pytest.mark.parametrize("mode", ["mask_depth", "mask", "depth", "rgb"])
def test_each_mode_trains_and_evaluates(
    stores: Stores, trained: dict[str, Path], tmp_path: Path, mode: str
) -> None:
    state = load_checkpoint(trained[mode])
    assert state["spec"]["in_channels"] == {"mask_depth": 2, "mask": 1, "depth": 1, "rgb": 3}[mode]
    summary = json.loads((trained[mode].parent / f"{mode}.json").read_text())
    assert summary["steps"] == 4 and summary["train_episodes"] == 3
    assert summary["held_out_episodes"] == 1 and np.isfinite(summary["loss"])
    datasets = {v: stores.dataset(v) for v in ("rice", "cereal")}
    report = evaluate(
        trained[mode], datasets, max_windows=12, out=tmp_path / "m.json", plots=tmp_path / "p"
    )
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert set(metrics) == {"held_out", "cereal", "inference_steps"}
    assert metrics["held_out"]["windows"] == 9 and metrics["held_out"]["episodes"] == 1
    assert metrics["cereal"]["windows"] == 12 and metrics["cereal"]["episodes"] == 2
    for m in (metrics["held_out"], metrics["cereal"]):
        assert 0 < m["mse"] < 10 and 0 < m["mse_action_units"] < 100
    assert report.sets == {k: metrics[k] for k in ("held_out", "cereal")}
    plot = (tmp_path / "p" / "cereal.csv").read_text().splitlines()
    assert plot[0] == "action_step,mse" and len(plot) == 1 + 4  # one row per executed step
    # The policy's observation of raw frames is the training store's own rows: bit for bit for
    # RGB; for model channels within the stated tolerance, as two frames batch differently from
    # the stage's episode batches (tests/agreement.py).
    policy = S2Policy.load(trained[mode], models=stores.models)
    frames = Store(stores.imported("rice")).array(CAMERA)[4:6]
    if mode == "rgb":
        np.testing.assert_array_equal(policy.observation(frames), frames)
    else:
        z = Store(stores.dataset("rice")).array(schema.spatial_semantic_key(CAMERA))[4:6]
        channels = {"mask_depth": [0, 1], "mask": [0], "depth": [1]}[mode]
        names = [schema.CHANNELS[c] for c in channels]
        assert_spatial_semantic_agrees(policy.observation(frames), z[:, channels], names)


def test_predict_on_raw_frames_equals_the_policy_on_the_datasets_features(
    stores: Stores, trained: dict[str, Path]
) -> None:
    for variant, prompt in (("rice", None), ("cereal", "cereal. bowl.")):
        imported = Store(stores.imported(variant))
        dataset = Store(stores.dataset(variant))
        frames = imported.array(CAMERA)[6:8]
        lowdim = {
            k: imported.array(k)[6:8]
            for k in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
        }
        live = S2Policy.load(trained["mask_depth"], models=stores.models, prompt=prompt)
        actions = live.predict(frames, lowdim)
        assert actions.shape == (4, 12) and actions.dtype == np.float32
        assert live.latency.features_s > 0 and live.latency.sampling_s > 0
        offline = S2Policy.load(trained["mask_depth"], features=False)
        z = dataset.array(schema.spatial_semantic_key(CAMERA))[6:8]
        seen = live.observation(frames)
        assert_spatial_semantic_agrees(seen, z)  # the dataset's features, within tolerance
        np.testing.assert_array_equal(actions, offline.predict_observation(seen, lowdim))
        # Same noise, same chunk: `reset` restarts it; the next call draws new noise.
        live.reset()
        np.testing.assert_array_equal(live.predict(frames, lowdim), actions)
        assert not np.array_equal(live.predict(frames, lowdim), actions)


def test_saved_and_loaded_policies_predict_identically(
    stores: Stores, trained: dict[str, Path], tmp_path: Path
) -> None:
    cfg = small(["depth"], resnet_widths=[16, 32])  # a two-stage encoder, kept in the spec
    data = load_experiment(cfg, dataset=stores.dataset("rice"))
    trainer = Trainer(cfg, data, "depth")
    trainer.run(tmp_path)
    in_memory = S2Policy(trainer.state(), features=False)
    loaded = S2Policy.load(tmp_path, features=False)
    assert loaded.spec.resnet_widths == (16, 32) and loaded.spec.feature_hw == (5, 5)
    batch = data.held_out.batch(np.arange(6)) if data.held_out else None
    assert batch is not None
    torch.testing.assert_close(
        in_memory.act(batch.images, batch.lowdim),
        loaded.act(batch.images, batch.lowdim),
        rtol=0,
        atol=0,
    )
    windows = load_eval_set(
        load_checkpoint(tmp_path)["data"], loaded.normalizer, dataset=stores.dataset("cereal")
    )
    assert len(windows) == 2 * 9


def test_checkpoints_of_another_version_or_with_objects_are_refused(
    trained: dict[str, Path], tmp_path: Path
) -> None:
    state = load_checkpoint(trained["mask"])
    old = tmp_path / "old.pt"
    save_checkpoint({**state, "schema_version": 0}, old)
    torch.save({**torch.load(old, weights_only=True), "schema_version": 0}, old)
    with pytest.raises(CheckpointError, match=r"schema_version 0 .* reads version 1: retrain"):
        S2Policy.load(old)
    marker = tmp_path / "pwned"

    class Hostile:
        def __reduce__(self) -> tuple[Any, ...]:
            return (Path.touch, (marker,))

    hostile = tmp_path / "hostile.pt"
    torch.save({"format": "s2-diffusion-policy", "schema_version": 1, "x": Hostile()}, hostile)
    with pytest.raises(CheckpointError, match=r"hostile.pt: refused: it holds Python objects"):
        load_checkpoint(hostile)
    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps({"format": "s2-diffusion-policy", "x": Hostile()}))
    with pytest.raises(CheckpointError, match=r"plain.pkl: (refused|not a readable torch)"):
        load_checkpoint(plain)
    assert not marker.exists()
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match=r"notes\.pt: not a readable torch checkpoint"):
        load_checkpoint(text)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="not an s2-pipeline policy checkpoint"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="no checkpoint here"):
        load_checkpoint(tmp_path / "missing")


def test_policy_refuses_per_episode_depth_and_other_feature_weights(
    stores: Stores, trained: dict[str, Path], tmp_path: Path
) -> None:
    state = load_checkpoint(trained["mask_depth"])
    features = state["data"]["features"]
    episode = {**features, "depth": {**features["depth"], "normalize": "episode"}}
    path = save_checkpoint(
        {**state, "data": {**state["data"], "features": episode}}, tmp_path / "episode.pt"
    )
    with pytest.raises(CheckpointError, match="depth normalised per episode, which needs the"):
        S2Policy.load(path, models=stores.models)
    S2Policy.load(path, features=False)  # offline evaluation on stores still works
    write_tiny_models(tmp_path / "other", seed=1)
    with pytest.raises(CheckpointError, match=r"the detector model's weights .* are not the"):
        S2Policy.load(trained["mask_depth"], models=ModelsConfig(dir=str(tmp_path / "other")))
    S2Policy.load(
        trained["mask_depth"], models=ModelsConfig(dir=str(tmp_path / "other")), check_weights=False
    )
    policy = S2Policy.load(trained["mask"], models=stores.models)
    with pytest.raises(ValueError, match=r"frames must be \(2, 128, 128, 3\) uint8 RGB"):
        policy.predict(np.zeros((2, 64, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="lowdim lacks 'robot0_eef_pos'"):
        policy.predict(np.zeros((2, 128, 128, 3), np.uint8), {"x": np.zeros((2, 3))})


def test_train_stage_errors_are_one_line(stores: Stores, tmp_path: Path, capsys) -> None:
    params = tmp_path / "params.yaml"
    params.write_text("experiments: {}\n")
    argv = [
        "nope",
        "--dataset",
        str(stores.dataset("rice")),
        "--metrics",
        str(tmp_path / "m"),
        "--plot",
        str(tmp_path / "p"),
        "--out",
        str(tmp_path / "o"),
        "--params",
        str(params),
    ]
    assert main(TRAIN_STAGE, argv) == 2
    err = capsys.readouterr().err
    assert err == (
        "train@nope: error: params.yaml: no experiment 'nope' under experiments "
        "(known: none defined)\n"
    )


@pytest.mark.parametrize("mode", ["mask_depth", "rgb"])
def test_the_policy_sees_its_images(stores: Stores, trained: dict[str, Path], mode: str) -> None:
    """Other images, the same low-dim and noise: other actions (a 1x1 feature map would give
    keypoints that never change, a policy blind to its camera)."""
    policy = S2Policy.load(trained[mode], features=False)
    cfg = small(["rgb"] if mode == "rgb" else ["mask", "depth"])
    data = load_experiment(cfg, dataset=stores.dataset("rice"))
    batch = data.train.batch(np.arange(4))
    policy.reset(0)
    a = policy.act(batch.images, batch.lowdim)
    policy.reset(0)
    b = policy.act(batch.images.flip(-1), batch.lowdim)
    assert not torch.equal(a, b)
    assert (a - b).abs().max() > 1e-4


def test_encoder_stages_set_the_feature_map_and_old_specs_read_as_resnet18() -> None:
    spec = ModelSpec(2, (40, 40), 3, 12, 16, 2, crop=0.9)  # crop 36
    assert spec.resnet_widths == (64, 128, 256, 512) and spec.feature_hw == (2, 2)
    assert dataclasses.replace(spec, resnet_widths=(32, 64)).feature_hw == (5, 5)
    assert dataclasses.replace(spec, resnet_widths=(32, 64, 128)).feature_hw == (3, 3)
    old = {k: v for k, v in spec.to_dict().items() if k != "resnet_widths"}
    assert ModelSpec.from_dict(old) == spec
    two = dataclasses.replace(spec, resnet_widths=(32, 64), pool="avg")
    assert ModelSpec.from_dict(json.loads(json.dumps(two.to_dict()))) == two
    assert two.cond_dim == 2 * (64 + 3)  # avg: the last stage's width per image


def test_images_too_small_for_keypoints_are_refused(stores: Stores, tmp_path: Path) -> None:
    cfg = small(["mask", "depth"], image_size=[32, 32], crop=0.9)
    data = load_experiment(cfg, dataset=stores.dataset("rice"))
    with pytest.raises(ConfigError, match=r"experiments\.small\.train: images of 32x32 cropped "
                       r"to 29x29 give the ResNet a 1x1 feature map, on which spatial-softmax "
                       r"keypoints carry no information"):  # fmt: skip
        train(cfg, data, tmp_path / "out", name="small")
    assert not (tmp_path / "out").exists()
    train(small(["mask", "depth"], image_size=[32, 32], pool="avg", steps=1), data,
          tmp_path / "avg", name="avg")  # fmt: skip
