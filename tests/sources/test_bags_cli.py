"""Sample bags, `s2 bags info` / `s2 import bags` and a params.yaml `kind: bags` section."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import cli
from pipeline.config import BagSourceConfig, parse_params
from pipeline.errors import StoreError
from pipeline.samples import bags as bag_sample
from pipeline.samples.scene import scoop_episode
from pipeline.sources.bags import check_config, import_bags
from pipeline.store import Store
from tests.sources.bag_helpers import cfg


@pytest.mark.slow
def test_sample_bags_import_like_the_scene(tmp_path):
    paths = bag_sample.write_sample_bags(tmp_path / "raw", "cereal", episodes=3, seed=4)
    assert [p.name for p in paths] == ["episode_0.bag", "episode_1", "episode_2"]
    assert next(paths[1].glob("*.db3")) and next(paths[2].glob("*.mcap"))
    c = cfg(
        image_topic=bag_sample.IMAGE_TOPIC,
        state_topic=bag_sample.STATE_TOPIC,
        action_topic=bag_sample.ACTION_TOPIC,
    )
    report = import_bags(c, tmp_path / "o.zarr", inputs=[tmp_path / "raw"])
    store = Store(tmp_path / "o.zarr")
    assert store.array("state").shape[1] == 7 and store.array("action").shape[1] == 6
    for i, e in enumerate(report.episodes):
        steps = int(np.random.default_rng([4, i]).integers(80, 101))
        scene = list(scoop_episode("cereal", steps, 4000 + i))
        assert e.frames == (steps * 50 - 10) // 100 + 1 and e.dropped == 0 and e.clock == "header"
        sl = store.episode_slice(i)
        action, state = store.array("action")[sl], store.array("state")[sl]
        images = store.array("eye_in_hand_image")[sl]
        for k in range(e.frames):
            s = scene[2 * k]
            np.testing.assert_allclose(action[k], s.action[:6], rtol=0, atol=1e-6)
            np.testing.assert_allclose(state[k], bag_sample.joint_positions(s.eef_pos), atol=1e-5)
            diff = np.abs(images[k].astype(int) - s.images["robot0_eye_in_hand"]).mean()
            # Odd episodes are JPEG (quality 90): about 4.4 grey levels off on this scene's
            # checked cloth and dotted bowls.
            assert diff == 0 if i % 2 == 0 else diff < 6
    with pytest.raises(StoreError, match="already exists; pass --force"):
        bag_sample.write_sample_bags(tmp_path / "raw", "rice", episodes=1)
    assert len(bag_sample.write_sample_bags(tmp_path / "raw", "rice", 1, force=True)) == 1
    names = sorted(p.name for p in (tmp_path / "raw").iterdir())
    assert names == [bag_sample.MARKER, "episode_0.bag"]
    (tmp_path / "raw" / "mine.bag").write_bytes(b"a bag the user put there")
    with pytest.raises(StoreError, match=r"holding \.s2-sample-bags\.json, episode_0\.bag, mine"):
        bag_sample.write_sample_bags(tmp_path / "raw", "rice", 1, force=True)
    assert (tmp_path / "raw" / "mine.bag").exists()


def test_cli_sample_info_import(tmp_path, capsys):
    raw, out = tmp_path / "raw", tmp_path / "o.zarr"
    assert cli.main(["sample", "bags", str(raw), "--episodes", "2", "--seed", "1"]) == 0
    assert cli.main(["bags", "info", str(raw), "--json"]) == 0
    infos = json.loads(capsys.readouterr().out.split("\n", 1)[1])
    assert [i["format"] for i in infos] == ["ros1", "ros2 sqlite3"]
    cam = next(t for t in infos[1]["topics"] if t["topic"] == bag_sample.IMAGE_TOPIC)
    assert cam["type"] == "sensor_msgs/msg/CompressedImage" and abs(cam["rate_hz"] - 10) < 0.5
    assert 0.01 < cam["stamp_lag_s"] < 0.05 and cam["image"].endswith("128x128")
    args = [
        "import",
        "bags",
        str(raw),
        str(out),
        "--fps",
        "5",
        "--image-topic",
        bag_sample.IMAGE_TOPIC,
    ]
    args += ["--state-topic", bag_sample.STATE_TOPIC, "--action-topic", bag_sample.ACTION_TOPIC]
    assert cli.main([*args, "--size", "64x64", "--joint-names", "panda_joint2,panda_joint1"]) == 0
    store = Store(out)
    assert store.array("state").shape[1:] == (2,) and store.array("eye_in_hand_image").shape[
        1:
    ] == (64, 64, 3)
    assert store.attrs["params"]["joint_names"] == ["panda_joint2", "panda_joint1"]
    capsys.readouterr()
    assert cli.main([*args, "--force", "--action-field", "torque"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "has no field 'torque'" in err


def test_params_section_builds_the_config():
    params = parse_params(
        {
            "sources": {
                "franka": {
                    "kind": "bags",
                    "path": "data/raw/franka",
                    "fps": 10,
                    "image_topic": "/camera/color/image_raw",
                    "action_topic": "/servo/ee_velocity_cmd",
                    "joint_names": ["a", "b"],
                    "size": "96x128",
                }
            }
        }
    )
    c = params.sources["franka"]
    assert isinstance(c, BagSourceConfig) and c.fps == 10.0 and c.image_key == "eye_in_hand_image"
    check_config(c)
