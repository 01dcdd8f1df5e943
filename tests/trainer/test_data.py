"""trainer.data: windows and padding, batches from real stores, normalisation, splits; and the
experiment params the train@ / evaluate@ stages list."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from pipeline import schema
from pipeline.config import (
    ExperimentConfig,
    check_experiment,
    experiment_keys,
    nest_experiment,
    parse_params,
)
from pipeline.errors import ConfigError
from pipeline.store import Store
from tests.conftest import REPO
from tests.trainer_stores import CAMERA, Stores
from trainer.data import load_experiment, split_episodes
from trainer.episodes import load_episodes, open_source, resize_frames
from trainer.windows import make_windows

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="session")
def stores(trainer_stores: Stores) -> Stores:
    return trainer_stores


def test_windows_and_padding_match_a_hand_computed_reference() -> None:
    # Episodes of 5 and 3 frames; horizon 4, 2 observation steps, 2 action steps: windows start
    # up to 1 step before an episode and end up to 1 after it, edge frames repeated.
    w = make_windows([5, 8], horizon=4, n_obs=2, n_act=2)
    rows = np.arange(len(w))
    assert w.frames(rows, 4).tolist() == [
        [0, 0, 1, 2],
        [0, 1, 2, 3],
        [1, 2, 3, 4],
        [2, 3, 4, 4],
        [5, 5, 6, 7],
        [5, 6, 7, 7],
    ]
    assert w.frames(rows, 2).tolist() == [[0, 0], [0, 1], [1, 2], [2, 3], [5, 5], [5, 6]]
    # diffusion_policy's defaults (16 / 2 / 8): an episode of n frames has n - 7 windows, so
    # every frame but the last 7 is once the current observation; shorter ones have none.
    assert len(make_windows([20], 16, 2, 8)) == 13
    assert len(make_windows([7, 15], 16, 2, 8)) == 1
    assert make_windows([7, 15], 16, 2, 8).frames(np.array([0]), 16).tolist() == [
        [7] * 2 + list(range(8, 15)) + [14] * 7
    ]


@pytest.mark.slow
def test_batch_holds_the_stores_rows(stores: Stores) -> None:
    cfg = ExperimentConfig(variant="rice", horizon=8, n_obs_steps=2, n_action_steps=4)
    data = load_experiment(cfg, dataset=stores.dataset("rice"))
    store = Store(stores.dataset("rice"))
    ends = store.episode_ends
    assert data.split.train == [0, 1, 2] and data.split.held_out == [3]  # the sample's filter keys
    assert len(data.train) == 3 * (12 - 8 + 3 + 1 + 1)
    rows = np.array([0, 1, 9, 26])  # episode 0's first two windows, episode 1's first, the last
    batch = data.train.batch(rows)
    z = store.array(schema.spatial_semantic_key(CAMERA))[: int(ends[2])]
    action = store.array("action")[: int(ends[2])]
    low = np.concatenate([store.array(k)[: int(ends[2])] for k in data.source.lowdim], axis=1)
    # Hand-computed frame indices of those windows (episodes of 12 frames back to back; the
    # last window starts 7 frames into episode 2, and repeats its last frame 3 times).
    obs_idx = [[0, 0], [0, 1], [12, 12], [31, 32]]
    act_idx = [
        [0, 0, 1, 2, 3, 4, 5, 6],
        [0, 1, 2, 3, 4, 5, 6, 7],
        [12, 12, 13, 14, 15, 16, 17, 18],
        [31, 32, 33, 34, 35, 35, 35, 35],
    ]
    np.testing.assert_array_equal(batch.images.numpy(), z[obs_idx].astype(np.float32) * 2 - 1)
    norm = data.normalizer
    np.testing.assert_allclose(
        norm.action.inverse(batch.action).numpy(), action[act_idx], atol=1e-5
    )
    np.testing.assert_allclose(norm.lowdim.inverse(batch.lowdim).numpy(), low[obs_idx], atol=1e-5)
    assert batch.action.min() >= -1 - 1e-6 and batch.action.max() <= 1 + 1e-6
    # Images read per window from the store give the same batch as images held in memory.
    lazy = load_experiment(cfg, dataset=stores.dataset("rice"), in_memory=False)
    assert not isinstance(lazy.train.episodes.images, np.ndarray)
    for a, b in zip(vars(lazy.train.batch(rows)).values(), vars(batch).values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_normaliser_from_stored_statistics_equals_computed(stores: Stores) -> None:
    """The dataset's stored per-episode statistics and the same computed from the imported
    rows (the RGB baseline's path) give one normaliser, fitted on training episodes only."""
    cfg = ExperimentConfig(variant="rice", horizon=8, n_obs_steps=2, n_action_steps=4)
    s2 = load_experiment(cfg, dataset=stores.dataset("rice"))
    rgb = load_experiment(
        ExperimentConfig(**{**vars(cfg), "obs": ["rgb"]}), imported=stores.imported("rice")
    )
    for a, b in zip(s2.normalizer.state().values(), rgb.normalizer.state().values(), strict=True):
        for key in ("scale", "offset"):
            torch.testing.assert_close(a[key], b[key])
    store = Store(stores.dataset("rice"))
    train_rows = store.array("action")[: int(store.episode_ends[2])]
    y = s2.normalizer.action(torch.from_numpy(train_rows)).numpy()
    varies = np.ptp(train_rows, axis=0) > 1e-6
    np.testing.assert_allclose(y[:, varies].min(axis=0), -1, atol=1e-5)
    np.testing.assert_allclose(y[:, varies].max(axis=0), 1, atol=1e-5)
    np.testing.assert_allclose(y[:, ~varies], 0, atol=1e-6)  # constant dimensions map to 0


def test_split_is_seeded_by_episode_without_filter_keys(stores: Stores) -> None:
    store = Store(stores.dataset("rice"))
    assert split_episodes(store, 0.5, 0).rule == "filter keys train/valid"
    store.filter_keys = lambda: {}  # type: ignore[method-assign]
    a, b, c = (split_episodes(store, 0.5, s) for s in (0, 0, 1))
    assert a == b and len(a.held_out) == 2 and sorted(a.train + a.held_out) == [0, 1, 2, 3]
    assert split_episodes(store, 0.0, 0).held_out == []
    assert {tuple(split_episodes(store, 0.5, s).held_out) for s in range(6)} != {tuple(a.held_out)}
    assert "seeded" in c.rule


def test_lowdim_and_camera_are_checked(stores: Stores) -> None:
    src = open_source(["mask"], None, None, dataset=stores.dataset("rice"))
    assert src.camera == CAMERA and src.channels == [0]
    assert src.lowdim == ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
    with pytest.raises(ConfigError, match=r"lowdim names 'joint_pos', which .* does not have"):
        open_source(["mask"], None, ["joint_pos"], dataset=stores.dataset("rice"))
    with pytest.raises(ConfigError, match="camera is 'wrist_image'"):
        open_source(["rgb"], "wrist_image", None, imported=stores.imported("rice"))
    # [rgb] given only the dataset reads the imported store the dataset was built from.
    rgb = open_source(["rgb"], None, None, dataset=stores.dataset("rice"), where="x")
    assert rgb.store.kind == "imported" and rgb.rgb
    eps = load_episodes(rgb, [1])
    assert isinstance(eps.images.take(np.array([[0, 1]])), np.ndarray)


def test_resize_is_an_area_mean_in_the_stored_layout() -> None:
    rng = np.random.default_rng(0)
    z = rng.random((3, 2, 8, 12)).astype(np.float16)
    small = resize_frames(z, (4, 6), rgb=False)
    want = z.astype(np.float32).reshape(3, 2, 4, 2, 6, 2).mean(axis=(3, 5)).astype(np.float16)
    assert small.dtype == np.float16
    np.testing.assert_array_equal(small, want)
    rgb = rng.integers(0, 256, (2, 8, 12, 3), dtype=np.uint8)
    out = resize_frames(rgb, (4, 6), rgb=True)
    want_rgb = rgb.astype(np.float32).reshape(2, 4, 2, 6, 2, 3).mean(axis=(2, 4))
    assert out.dtype == np.uint8 and out.shape == (2, 4, 6, 3)
    np.testing.assert_array_equal(out, np.round(want_rgb).astype(np.uint8))
    assert resize_frames(rgb, None, rgb=True) is rgb


def test_dvc_yaml_lists_exactly_the_keys_each_stage_reads() -> None:
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    for stage in ("train", "evaluate"):
        listed = stages[stage]["do"]["params"]
        assert listed == [f"experiments.${{key}}.{k}" for k in experiment_keys(stage)]
    assert experiment_keys("train") == ["variant", "train"]
    assert experiment_keys("evaluate") == ["variant", "eval"]
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for name, exp in params["experiments"].items():  # DVC needs every listed key present
        missing = set(experiment_keys("train") + experiment_keys("evaluate")) - set(exp)
        assert not missing, f"experiments.{name} lacks {missing}"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"obs": ["rgb", "mask"]},
            r"train\.obs is \['rgb', 'mask'\]; it must be one of \[mask, depth\]",
        ),
        ({"obs": ["normals"]}, r"train\.obs\[0\] is 'normals'; allowed: 'mask', 'depth', 'rgb'"),
        (
            {"horizon": 10},
            r"train\.horizon \(10\) must be divisible by 2\^\(len\(down_dims\) - 1\) = 4",
        ),
        ({"down_dims": [30, 64]}, r"train\.down_dims is \[30, 64\]; .* multiple of n_groups \(8\)"),
        ({"resnet_widths": [24, 64]}, r"train\.resnet_widths is \[24, 64\]; .* multiple of 16"),
        ({"resnet_widths": []}, r"train\.resnet_widths is \[\]; it needs at least one stage"),
        ({"n_action_steps": 16}, r"train: n_obs_steps - 1 \+ n_action_steps \(1 \+ 16\) must not"),
        ({"image_size": [64]}, r"train\.image_size is \[64\]; it must be \[height, width\]"),
        ({"steps": 0}, r"train\.steps is 0; it must be at least 1"),
        ({"eval_on": ["wheat"]}, r"eval\.eval_on names 'wheat', which is not in variants"),
        ({"variant": "wheat"}, r"variant names 'wheat', which is not in variants"),
    ],
)
def test_experiment_params_are_checked(change: dict[str, object], message: str) -> None:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for key, value in nest_experiment(change).items():  # each key into its own dict
        exp = params["experiments"]["s2_rice"]
        exp[key] = {**exp[key], **value} if isinstance(value, dict) else value
    with pytest.raises(ConfigError, match=r"params.yaml: experiments\.s2_rice\." + message):
        parse_params(params)


def test_repository_experiments_are_the_papers_modes() -> None:
    params = parse_params(yaml.safe_load((REPO / "params.yaml").read_text()))
    assert params.experiments["s2_rice"].obs == ["mask", "depth"]
    assert params.experiments["rgb_rice"].obs == ["rgb"]
    default = check_experiment(ExperimentConfig(variant="v"), "x")
    assert (default.horizon, default.n_obs_steps, default.n_action_steps) == (16, 2, 8)
    assert (default.lr, default.warmup_steps, default.down_dims) == (1e-4, 500, [256, 512, 1024])
