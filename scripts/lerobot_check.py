"""Run by lerobot's own Python (scripts/lerobot_env.sh builds it), never by .venv: lerobot
itself reads an export of s2-pipeline, and writes the same frames its own way.

    .venv-lerobot/bin/python scripts/lerobot_check.py load EXPORT EXPECTED.npz
    .venv-lerobot/bin/python scripts/lerobot_check.py write EXPECTED.npz OUT FPS
    .venv-lerobot/bin/python scripts/lerobot_check.py sample tests/data/lerobot_written

`load`: `LeRobotDataset` opens the export and every frame it returns is compared with the
arrays s2-pipeline exported (EXPECTED.npz, written by benchmarks/export.py): state, action,
mask and depth exactly, RGB by PSNR against the source frames; lerobot's `compute_episode_stats`
and `aggregate_stats` recompute the numeric features' statistics, compared with meta/stats.json.
`write`: the same frames through `LeRobotDataset.create`, `add_frame` and `save_episode`,
timed. `sample`: the small dataset the tests import (`sample_frames`). Prints one JSON
object.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else float(10 * np.log10(255**2 / mse))


def load(export: Path, expected: Path) -> dict[str, Any]:
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    want = dict(np.load(expected, allow_pickle=False))
    cams = [str(c) for c in want["cameras"]]
    ds = LeRobotDataset("s2/export", root=export, video_backend="pyav")
    n = len(ds)
    out: dict[str, Any] = {"frames": n, "episodes": ds.num_episodes, "fps": ds.fps}
    exact = {"action": True, "observation.state": True}
    rgb: dict[str, list[float]] = {c: [] for c in cams}
    for c in cams:
        exact[f"{c}_mask"] = exact[f"{c}_depth"] = True
    for i in range(n):
        item = ds[i]
        for key in ("action", "observation.state"):
            exact[key] &= bool(np.array_equal(item[key].numpy(), want[key][i]))
        for c in cams:
            base = f"observation.images.{c}"
            mask = item[f"{base}_mask"].numpy()[0]
            exact[f"{c}_mask"] &= bool(np.array_equal(np.rint(mask * 255), want[f"{c}_mask"][i]))
            depth = item[f"{base}_depth"].numpy()[0]
            exact[f"{c}_depth"] &= bool(np.array_equal(depth, want[f"{c}_depth"][i]))
            frame = np.rint(item[base].numpy().transpose(1, 2, 0) * 255)
            rgb[c].append(_psnr(frame, want[f"{c}_rgb"][i]))
    out["exact"] = exact
    out["rgb_psnr_min"] = {c: min(v) for c, v in rgb.items()}
    out["rgb_psnr_mean"] = {c: float(np.mean(v)) for c, v in rgb.items()}
    ends = np.cumsum(want["lengths"])
    feats = {k: ds.meta.features[k] for k in ("action", "observation.state")}
    episodes = []
    for start, stop in zip([0, *ends[:-1]], ends, strict=True):
        data = {k: want[k][start:stop] for k in feats}
        episodes.append(compute_episode_stats(data, feats))
    theirs = aggregate_stats(episodes)
    diffs = {}
    for key in feats:
        for stat, value in theirs[key].items():
            ours = np.asarray(ds.meta.stats[key][stat], np.float64)
            # beyond a 1e-4 relative difference; lerobot computes float32 features in float32
            # (std as the root of mean-of-squares minus squared mean: a constant column of
            # 0.02 gets 1.8e-5, not 0), s2-pipeline in float64
            theirs_v = np.asarray(value, np.float64)
            err = np.abs(ours - theirs_v) - 1e-4 * np.abs(theirs_v)
            diffs[f"{key}/{stat}"] = float(np.max(err))
    out["stats_max_abs_diff"] = max(diffs.values())
    out["stats_worst"] = max(diffs, key=lambda k: diffs[k])
    return out


def write(expected: Path, root: Path, fps: int) -> dict[str, Any]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    want = dict(np.load(expected, allow_pickle=False))
    cams = [str(c) for c in want["cameras"]]
    h, w = want[f"{cams[0]}_rgb"].shape[1:3]
    names = ["height", "width", "channels"]
    features: dict[str, Any] = {
        "action": {"dtype": "float32", "shape": want["action"].shape[1:], "names": None},
        "observation.state": {
            "dtype": "float32",
            "shape": want["observation.state"].shape[1:],
            "names": None,
        },
    }
    for c in cams:
        base = f"observation.images.{c}"
        features[base] = {"dtype": "video", "shape": (h, w, 3), "names": names}
        # lerobot 0.4.4's image writer makes no picture of an (H, W, 1) array (it logs the
        # error and goes on), so its own path takes the channels as (H, W, 3) images
        features[f"{base}_mask"] = {"dtype": "image", "shape": (h, w, 3), "names": names}
        features[f"{base}_depth"] = {"dtype": "image", "shape": (h, w, 3), "names": names}
    start = time.perf_counter()
    ds = LeRobotDataset.create("s2/bench", fps=fps, features=features, root=root)
    frame = 0
    for length, task in zip(want["lengths"], want["tasks"], strict=True):
        for _ in range(int(length)):
            item: dict[str, Any] = {"task": str(task)}
            for key in ("action", "observation.state"):
                item[key] = want[key][frame]
            for c in cams:
                base = f"observation.images.{c}"
                item[base] = want[f"{c}_rgb"][frame]
                item[f"{base}_mask"] = np.repeat(want[f"{c}_mask"][frame][..., None], 3, 2)
                item[f"{base}_depth"] = np.repeat(want[f"{c}_depth"][frame][..., None], 3, 2)
            ds.add_frame(item)
            frame += 1
        ds.save_episode()
    ds.finalize()
    return {"seconds": time.perf_counter() - start, "frames": frame}


def sample_frames(episode: int, n: int, size: int = 32) -> dict[str, np.ndarray]:
    """The tests' lerobot-written sample (tests/data/lerobot_written): smooth moving
    gradients (a camera video and an RGB image feature), seeded state and actions. The same
    function in both environments (numpy's PCG64 stream is stable), so the test recomputes
    what lerobot was given."""
    rng = np.random.default_rng(100 + episode)
    y, x = np.mgrid[0:size, 0:size]
    t = np.arange(n)[:, None, None]
    r = (x[None] * 6 + t * 9 + episode * 40) % 256
    g = (y[None] * 6 + t * 5) % 256
    b = np.broadcast_to((x + y)[None] * 3 % 256, r.shape)
    front = np.stack([r, g, b], -1).astype(np.uint8)
    return {
        "observation.images.front": front,
        "observation.image": front[:, ::-1].copy(),
        "observation.state": rng.normal(size=(n, 4)).astype(np.float32),
        "action": rng.normal(size=(n, 3)).astype(np.float32),
    }


SAMPLE_LENGTHS = (7, 5)
SAMPLE_TASKS = ("push the block left", "push the block right")


def sample(root: Path) -> dict[str, Any]:
    """Write tests/data/lerobot_written with lerobot's own create / add_frame / save_episode."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    names = ["height", "width", "channels"]
    features = {
        "observation.images.front": {"dtype": "video", "shape": (32, 32, 3), "names": names},
        "observation.image": {"dtype": "image", "shape": (32, 32, 3), "names": names},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (3,), "names": None},
    }
    ds = LeRobotDataset.create("s2/sample", fps=10, features=features, root=root)
    for episode, (n, task) in enumerate(zip(SAMPLE_LENGTHS, SAMPLE_TASKS, strict=True)):
        frames = sample_frames(episode, n)
        for i in range(n):
            ds.add_frame({"task": task, **{k: v[i] for k, v in frames.items()}})
        ds.save_episode()
    ds.finalize()
    return {"episodes": len(SAMPLE_LENGTHS), "root": str(root)}


def main() -> None:
    what = sys.argv[1]
    if what == "load":
        result = load(Path(sys.argv[2]), Path(sys.argv[3]))
    elif what == "sample":
        result = sample(Path(sys.argv[2]))
    else:
        result = write(Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
