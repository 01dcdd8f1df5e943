"""Damaged and odd LeRobot v3.0 folders: each imports what the intact folder holds (its actions,
state, masks and depth; the lossy video frames are not compared), or is refused in one line
with exit status 2; never a traceback, a hang or a partial output.

From one small export (two cameras' worth of videos, mask and depth images, state, actions)
come the variants: every file cut short, JSON and video bytes flipped, info.json edited (the
version, fps, features, shapes, path templates that leave the folder), the episodes and data
parquet files rewritten with pyarrow (rows dropped, indices and spans wrong, NaN actions,
ragged vectors, images that are not images) and files removed. Each runs as
`s2 import lerobot` in a fuzz worker (tests/fuzz.py); the totals print at the end of the run.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.config import LerobotSourceConfig
from pipeline.exports.lerobot import export_lerobot
from pipeline.sources.lerobot import import_lerobot
from pipeline.store import Store
from tests.exports.test_lerobot import build_dataset_store
from tests.fuzz import Pool, Tally, cli_job, cut, flip, verdict

pytestmark = pytest.mark.slow

EPISODES = "meta/episodes/chunk-000/file-000.parquet"
DATA = "data/chunk-000/file-000.parquet"
Edit = Callable[[Path], None]


def _info(change: Callable[[dict[str, Any]], Any]) -> Edit:
    def edit(root: Path) -> None:
        info = json.loads((root / "meta/info.json").read_text())
        result = change(info)
        (root / "meta/info.json").write_text(json.dumps(info if result is None else result))

    return edit


def _feature(key: str, **values: Any) -> Edit:
    return _info(lambda info: info["features"][key].update(values))


def _table(path: str, change: Callable[[pa.Table], pa.Table]) -> Edit:
    def edit(root: Path) -> None:
        pq.write_table(change(pq.read_table(root / path)), root / path)

    return edit


def _set(column: str, make: Callable[[pa.Table], Any]) -> Callable[[pa.Table], pa.Table]:
    def change(t: pa.Table) -> pa.Table:
        i = t.column_names.index(column)
        return t.set_column(i, column, pa.array(make(t)))

    return change


def _rows(t: pa.Table, key: str) -> list[Any]:
    return t.column(key).to_pylist()


def _video(root: Path) -> Path:
    return sorted(root.glob("videos/*/chunk-000/file-000.mp4"))[0]


def _first_key(root: Path, suffix: str) -> str:
    feats = json.loads((root / "meta/info.json").read_text())["features"]
    return next(k for k in feats if k.endswith(suffix))


def _mask_garbage(root: Path) -> None:
    key = _first_key(root, "_mask")
    t = pq.read_table(root / DATA)
    blobs = [
        {"bytes": b"not a png" if i == 3 else r["bytes"], "path": None}
        for i, r in enumerate(_rows(t, key))
    ]
    i = t.column_names.index(key)
    pq.write_table(t.set_column(i, key, pa.array(blobs, t.schema.field(key).type)), root / DATA)


def _rename(src: str, dest: str) -> Edit:
    return lambda root: (root / src).rename(root / dest)


def _remove(where: Callable[[Path], Path]) -> Edit:
    def edit(root: Path) -> None:
        p = where(root)
        shutil.rmtree(p) if p.is_dir() else p.unlink()

    return edit


EDITS: dict[str, Edit] = {
    "info_is_list": _info(lambda info: [info]),
    "info_not_utf8": lambda root: (root / "meta/info.json").write_bytes(b'{"fps": "\xff"}'),
    "version_v2_1": _info(lambda info: info.update(codebase_version="v2.1")),
    "fps_zero": _info(lambda info: info.update(fps=0)),
    "fps_negative": _info(lambda info: info.update(fps=-20)),
    "fps_text": _info(lambda info: info.update(fps="20")),
    "fps_bool": _info(lambda info: info.update(fps=True)),
    "fps_huge": _info(lambda info: info.update(fps=1e12)),
    "fps_halved": _info(lambda info: info.update(fps=10)),  # frames no longer at their times
    "features_list": _info(lambda info: info.update(features=[1, 2])),
    "no_action": _info(lambda info: info["features"].pop("action") and None),
    "no_episode_index": _info(lambda info: info["features"].pop("episode_index") and None),
    "action_text_dtype": _feature("action", dtype="text"),
    "action_wider": _feature("action", shape=[13]),
    "action_shape_text": _feature("action", shape="12"),
    "action_shape_zero": _feature("action", shape=[0]),
    "state_matrix": _feature("observation.state", shape=[2, 3]),
    "evil_feature_name": _info(
        lambda info: info["features"].update(
            {"../evil": {"dtype": "float32", "shape": [1], "names": None}}
        )
    ),
    "data_path_outside": _info(lambda info: info.update(data_path="../../x/{chunk_index}.pq")),
    "data_path_bad_field": _info(lambda info: info.update(data_path="data/{nope}.parquet")),
    "data_path_absolute": _info(lambda info: info.update(data_path="/etc/{chunk_index}")),
    "video_path_null": _info(lambda info: info.update(video_path=None)),
    "video_path_outside": _info(
        lambda info: info.update(video_path="../{video_key}/{chunk_index}.mp4")
    ),
    "total_episodes_wrong": _info(lambda info: info.update(total_episodes=99)),
    "image_side_huge": lambda root: _feature(_first_key(root, "_mask"), shape=[9000, 9000, 1])(
        root
    ),
    "image_side_wrong": lambda root: _feature(_first_key(root, "_depth"), shape=[30, 32, 1])(root),
    "video_side_wrong": lambda root: _feature(_first_key(root, "_left"), shape=[30, 32, 3])(root),
    "episode_dropped": _table(EPISODES, lambda t: t.slice(1)),
    "episode_twice": _table(EPISODES, lambda t: pa.concat_tables([t, t.slice(0, 1)])),
    "episode_length_wrong": _table(EPISODES, _set("length", lambda t: [5] * t.num_rows)),
    "episode_span_gap": _table(
        EPISODES,
        _set("dataset_from_index", lambda t: [x + 1 for x in _rows(t, "dataset_from_index")]),
    ),
    "episode_index_negative": _table(
        EPISODES, _set("episode_index", lambda t: [-1, *_rows(t, "episode_index")[1:]])
    ),
    "tasks_not_text": _table(EPISODES, _set("tasks", lambda t: [[1]] * t.num_rows)),
    "data_file_missing_index": _table(
        EPISODES, _set("data/file_index", lambda t: [7] * t.num_rows)
    ),
    "video_from_negative": lambda root: _table(
        EPISODES,
        _set(f"videos/{_first_key(root, '_left')}/from_timestamp", lambda t: [-1.0] * t.num_rows),
    )(root),
    "video_from_past_end": lambda root: _table(
        EPISODES,
        _set(f"videos/{_first_key(root, '_left')}/from_timestamp", lambda t: [100.0] * t.num_rows),
    )(root),
    "data_no_action": _table(DATA, lambda t: t.drop_columns(["action"])),
    "data_rows_dropped": _table(DATA, lambda t: t.slice(0, t.num_rows - 2)),
    "data_action_nan": _table(
        DATA, _set("action", lambda t: [[float("nan")] * 12, *_rows(t, "action")[1:]])
    ),
    "data_action_ragged": _table(
        DATA, _set("action", lambda t: [[0.0] * 11, *_rows(t, "action")[1:]])
    ),
    "data_action_text": _table(DATA, _set("action", lambda t: [["a"] * 12] * t.num_rows)),
    "data_frames_shuffled": _table(
        DATA, _set("frame_index", lambda t: list(reversed(_rows(t, "frame_index"))))
    ),
    "data_mask_not_png": _mask_garbage,
    "no_tasks_file": _remove(lambda root: root / "meta/tasks.parquet"),  # not read: imported
    "no_video_file": _remove(_video),
    "no_data_file": _remove(lambda root: root / DATA),
    "no_episodes": _remove(lambda root: root / "meta/episodes"),
    "no_info": _remove(lambda root: root / "meta/info.json"),
    "video_is_folder": lambda root: (_video(root).unlink(), _video_dir(root).mkdir()),
    "data_is_json": lambda root: (root / DATA).write_text("{}"),
}


def _video_dir(root: Path) -> Path:
    return sorted(root.glob("videos/*/chunk-000"))[0] / "file-000.mp4"


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Store]:
    root = tmp_path_factory.mktemp("hostile_lerobot")
    dataset = build_dataset_store(root / "build", size=32, demos=2)
    export = root / "export"
    export_lerobot(dataset, export, fps=20)
    import_lerobot(LerobotSourceConfig("lerobot", str(export)), root / "reference.zarr")
    return export, Store(root / "reference.zarr")


def _variants(export: Path, dest: Path) -> list[tuple[str, Path]]:
    rng = np.random.default_rng(18)
    out: list[tuple[str, Path]] = [("original", export)]
    files = sorted(p.relative_to(export) for p in export.rglob("*") if p.is_file())
    n = 0

    def copy(name: str, change: Callable[[Path], Any]) -> None:
        nonlocal n
        root = dest / f"v{n:03d}" / "ds"
        n += 1
        shutil.copytree(export, root)
        change(root)
        out.append((name, root))

    for rel in files:
        for k in range(2):
            copy(f"cut_{rel.as_posix()}_{k}", lambda r, rel=rel: _damage(r / rel, cut, rng))
        if rel.suffix in (".json", ".mp4"):
            for k in range(3):
                copy(f"flip_{rel.as_posix()}_{k}", lambda r, rel=rel: _damage(r / rel, flip, rng))
    for name, edit in EDITS.items():
        copy(name, edit)
    return out


def _damage(path: Path, how: Callable[[bytes, np.random.Generator], bytes], rng: Any) -> None:
    path.write_bytes(how(path.read_bytes(), rng))


def _same(store: Path, reference: Store) -> str | None:
    got = Store(store, "imported")
    if not np.array_equal(got.episode_ends, reference.episode_ends):
        return "other episode ends"
    for key in reference.data_keys():
        if key in reference.cameras():
            continue  # lossy video frames: a flipped byte may decode to other pixels
        if not np.array_equal(got.read(f"data/{key}"), reference.read(f"data/{key}")):
            return f"{key} differs"
    return None


def test_damaged_lerobot_folders(tmp_path: Path, fuzz_pool: Pool, base: tuple[Path, Store]) -> None:
    export, reference = base
    variants = _variants(export, tmp_path)
    assert len(variants) >= 60
    outs = [tmp_path / f"out{i:03d}.zarr" for i in range(len(variants))]
    jobs = [cli_job("import", "lerobot", p, o) for (_, p), o in zip(variants, outs, strict=True)]
    results = fuzz_pool.map(jobs)
    tally = Tally("lerobot")
    for (name, _), out, result in zip(variants, outs, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        if kind == "imported" and (why := _same(out, reference)):
            tally.not_exact(name, why)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 40
    named = dict(zip([n for n, _ in variants], results, strict=True))
    assert "fps" in named["fps_zero"]["stderr"]
    assert "outside the dataset folder" in named["data_path_outside"]["stderr"]
    assert "NaN" in named["data_action_nan"]["stderr"]
    assert verdict(named["no_tasks_file"], None) == "imported"
