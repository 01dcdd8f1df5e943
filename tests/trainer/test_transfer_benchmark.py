"""benchmarks/transfer.py: the Wilson interval, and `--quick` end to end as a user runs it."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

pytestmark = pytest.mark.slow  # runs the transfer benchmark

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "benchmarks" / "transfer.py"


def load_benchmark() -> ModuleType:
    spec = importlib.util.spec_from_file_location("transfer_benchmark", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_wilson_interval_matches_hand_computed_values() -> None:
    wilson = load_benchmark().wilson
    # 0 of 50: [0, z^2/n / (1 + z^2/n)]; 50 of 50 mirrors it; 25 of 50 is symmetric about 0.5.
    lo, hi = wilson(0, 50)
    assert lo == 0.0 and hi == pytest.approx(0.07135, abs=1e-4)
    lo, hi = wilson(50, 50)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(1 - 0.07135, abs=1e-4)
    lo, hi = wilson(25, 50)
    assert lo == pytest.approx(1 - hi) and lo == pytest.approx(0.3664, abs=1e-3)
    assert wilson(0, 0) == (0.0, 1.0)


def test_summary_goals_follow_the_issue() -> None:
    summarise = load_benchmark().summarise

    def result(train: int, unseen: list[int]) -> dict[str, object]:
        closed = {"rice": {"successes": train, "episodes": 50}}
        closed |= {f"u{i}": {"successes": k, "episodes": 50} for i, k in enumerate(unseen)}
        return {"closed_loop": closed}

    results = {"s2": result(48, [45, 47]), "rgb": result(40, [10, 12])}
    s = summarise(results, "rice", ["u0", "u1"])
    assert s["policies"]["s2"]["unseen_success"] == pytest.approx(0.92)
    assert s["policies"]["s2"]["drop_points"] == pytest.approx(4.0)
    assert s["policies"]["rgb"]["drop_points"] == pytest.approx(58.0)
    assert s["goals"] == {
        "s2_unseen_within_10_points": True,
        "s2_unseen_at_least_80": True,
        "rgb_unseen_40_points_below": True,
    }
    s = summarise({"s2": result(48, [30, 30]), "rgb": result(20, [10, 10])}, "rice", ["u0", "u1"])
    assert s["goals"] == {
        "s2_unseen_within_10_points": False,
        "s2_unseen_at_least_80": False,
        "rgb_unseen_40_points_below": False,
    }


def test_quick_runs_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "metrics.json"
    cmd = [sys.executable, str(SCRIPT), "--quick", "--workdir", str(tmp_path / "w")]
    res = subprocess.run(
        [*cmd, "--out", str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr[-3000:]
    metrics = json.loads(out.read_text())  # dvc metrics show: the goals and the summaries
    assert set(metrics) == {"features", "smoke_models", "train_instance", "policies", "goals"}
    assert metrics["smoke_models"] is False  # ground truth
    m = json.loads((tmp_path / "w" / "results.json").read_text())  # everything
    assert m["features"] == "ground_truth" and m["train_instance"] == "rice"
    assert m["policies"] == metrics["policies"] and m["goals"] == metrics["goals"]
    assert set(m["results"]) == {"rgb", "mask", "depth", "s2"}
    instances = ["rice", *m["unseen_instances"]]
    assert len(m["unseen_instances"]) >= 2 and "rice" not in m["unseen_instances"]
    for name, r in m["results"].items():
        assert r["obs"] == {"rgb": ["rgb"], "mask": ["mask"], "depth": ["depth"],
                            "s2": ["mask", "depth"]}[name]  # fmt: skip
        assert list(r["closed_loop"]) == instances
        for c in r["closed_loop"].values():
            assert c["episodes"] == m["size"]["episodes"]
            assert 0 <= c["successes"] <= c["episodes"]
        assert set(r["offline_mse"]) == {"held_out", *instances}
        assert all(v >= 0 for v in r["offline_mse"].values())
        p = m["policies"][name]
        assert p["train_ci"][0] <= p["train_success"] <= p["train_ci"][1]
        assert p["offline_mse_train"] == r["offline_mse"]["rice"]
    assert set(m["goals"]) == {
        "s2_unseen_within_10_points",
        "s2_unseen_at_least_80",
        "rgb_unseen_40_points_below",
    }
    lines = res.stdout.strip().splitlines()
    assert lines[-1].startswith("ratio unseen/train success, S2")  # the ratios come last
    assert any(line.startswith("S2 (mask+depth)  rice (train)") for line in lines)
    # Nothing is written next to the caller, only in the work folder and at --out (and the
    # digest cache the test fixture puts here).
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "cache") == ["metrics.json", "w"]


def test_the_full_recipe_leaves_the_keypoints_a_5x5_map() -> None:
    """ResNet-18 on the benchmark's 40 px frames leaves a 2x2 map, too coarse to learn the task
    (measured: S² 15% on its own training instance); the recipe's two stages leave 5x5."""
    from trainer.train import model_spec

    bench = load_benchmark()
    side = bench.FULL.image
    record = {"image_shape": [2, side, side], "lowdim_dim": 3, "action_dim": 12}
    spec = model_spec(bench.experiment(bench.FULL, ["mask", "depth"]), record)
    assert spec.resnet_widths == (32, 64) and spec.feature_hw == (5, 5)
