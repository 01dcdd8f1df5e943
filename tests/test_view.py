"""`s2 view --save`: a store's episode as a Rerun recording, read back with Rerun's own reader."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline import schema
from pipeline.store import Store
from tests.exports.conftest import build_gt_dataset

rerun = pytest.importorskip("rerun", reason="rerun-sdk is not installed (the `view` extra)")
from rerun.chunk import RrdReader  # noqa: E402

Run = Callable[..., tuple[int, str, str]]


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """sample HDF5 -> imported rice.zarr, depth.zarr, mask.zarr, ds.zarr (3 episodes of 9)."""
    root = tmp_path_factory.mktemp("view")
    build_gt_dataset(root)
    return root


def read_back(path: Path) -> dict[str, dict[str, list[Any]]]:
    """Each temporal entity's columns, rows ordered by frame_index, as Rerun reads the file."""
    found: dict[str, dict[str, list[Any]]] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        cols = found.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    for cols in found.values():
        order = np.argsort(cols["frame_index"], kind="stable")
        for name in cols:
            cols[name] = [cols[name][i] for i in order]
    return found


def _expected(vector_store: Store, cams: list[str], channels: list[str]) -> set[str]:
    names = {f"/{c}/{ch}" for c in cams for ch in channels}
    for key in vector_store.vectors():
        arr = vector_store.array(key)
        names |= {f"/{key}/{d}" for d in range(arr.shape[1] if arr.ndim == 2 else 1)}
    return names


@pytest.mark.slow
def test_dataset_episode(stores: Path, run_cli: Run) -> None:
    out = stores / "ds.rrd"
    rc, stdout, err = run_cli("view", stores / "ds.zarr", "--episode", 1, "--save", out)
    assert rc == 0, err
    ds, imported = Store(stores / "ds.zarr"), Store(stores / "rice.zarr")
    cams = list(ds.attrs[schema.ATTR_CAMERAS])
    RrdReader(out).store()  # a complete file: its footer is there (a truncated one has none)
    got = read_back(out)
    assert set(got) == _expected(ds, cams, ["rgb", "mask", "depth", "rgb/detections"])
    assert len(got) == 33 and f"{len(got)} entities" in stdout
    sl = ds.episode_slice(1)
    n = sl.stop - sl.start
    assert n == 9
    for entity, cols in got.items():  # every entity has every frame of the episode, once
        assert cols["frame_index"] == list(range(n)), entity
        assert [t.total_seconds() for t in cols["timestamp"]] == pytest.approx(
            [t / 10.0 for t in range(n)]
        )
    action = ds.read_rows("action", sl)
    for d in range(action.shape[1]):
        logged = [v[0] for v in got[f"/action/{d}"]["Scalars:scalars"]]
        np.testing.assert_allclose(logged, action[:, d].astype(np.float64))
    # The RGB is the imported store's, byte for byte.
    cam = cams[0]
    buffers = got[f"/{cam}/rgb"]["Image:buffer"]
    frames = imported.read_rows(cam, sl)
    assert bytes(buffers[3][0]) == frames[3].tobytes()
    # The boxes are the mask store's detections, labelled with the prompt's classes.
    mask = Store(stores / "mask.zarr")
    det = {k: mask.read_rows(v, sl) for k, v in schema.detection_keys(cam).items()}
    labels = got[f"/{cam}/rgb/detections"]["Boxes2D:labels"]
    assert [len(x) for x in labels] == det["count"].tolist()
    assert {lab.split()[0] for frame in labels for lab in frame} <= {"rice", "bowl"}
    assert not [p for p in stores.iterdir() if "partial" in p.name]


def test_mask_and_imported_stores(stores: Path, run_cli: Run) -> None:
    imported = Store(stores / "rice.zarr")
    cams = imported.cameras()
    rc, _, err = run_cli("view", stores / "mask.zarr", "--save", stores / "m.rrd")
    assert rc == 0, err
    got = read_back(stores / "m.rrd")
    # A mask store: the mask and detections, the RGB and vectors of its imported store.
    assert set(got) == _expected(imported, cams, ["rgb", "mask", "rgb/detections"])
    assert all(len(c["frame_index"]) == 9 for c in got.values())
    out = stores / "i.rrd"
    rc, _, err = run_cli(
        "view", stores / "rice.zarr", "--camera", cams[1], "--episode", 2, "--save", out
    )
    assert rc == 0, err
    got = read_back(stores / "i.rrd")
    assert set(got) == _expected(imported, [cams[1]], ["rgb"])
    sl = imported.episode_slice(2)
    frames = imported.read_rows(cams[1], sl)
    assert bytes(got[f"/{cams[1]}/rgb"]["Image:buffer"][8][0]) == frames[8].tobytes()


@pytest.mark.slow
def test_force_replaces_only_a_recording(stores: Path, run_cli: Run) -> None:
    out = stores / "f.rrd"
    assert run_cli("view", stores / "depth.zarr", "--save", out)[0] == 0
    first = out.stat().st_ino
    rc, _, err = run_cli("view", stores / "depth.zarr", "--save", out)
    assert rc == 2 and "--force" in err and err.count("\n") == 1
    rc, _, err = run_cli("view", stores / "depth.zarr", "--save", out, "--force", "--episode", 2)
    assert rc == 0, err
    assert out.stat().st_ino != first  # renamed into place, not written over
    assert all(len(c["frame_index"]) == 9 for c in read_back(out).values())
    other = stores / "notes.rrd"
    other.write_text("mine\n")
    rc, _, err = run_cli("view", stores / "depth.zarr", "--save", other, "--force")
    assert rc == 2 and "Rerun recording" in err
    assert other.read_text() == "mine\n"


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--episode", "3"], "--episode 3: "),
        (["--episode", "-1"], "has 3 episodes"),
        (["--camera", "nope"], "--camera 'nope'"),
        (["--fps", "0"], "--fps is 0.0"),
    ],
)
def test_refusals(stores: Path, run_cli: Run, args: list[str], says: str) -> None:
    out = stores / "refused.rrd"
    rc, _, err = run_cli("view", stores / "ds.zarr", "--save", out, *args)
    assert rc == 2 and says in err, err
    assert err.startswith("s2: error: ") and err.count("\n") == 1
    assert not out.exists()
    assert not [p for p in stores.iterdir() if "refused" in p.name]


def test_refuses_what_is_not_a_store_or_an_rrd(stores: Path, run_cli: Run) -> None:
    rc, _, err = run_cli("view", stores / "rice.hdf5", "--save", stores / "x.rrd")
    assert rc == 2 and "not a zarr store" in err and not (stores / "x.rrd").exists()
    rc, _, err = run_cli("view", stores / "ds.zarr", "--save", stores / "x.png")
    assert rc == 2 and ".rrd" in err and not (stores / "x.png").exists()
    rc, _, err = run_cli("view", stores / "ds.zarr", "--save", stores / "ds.zarr" / "x.rrd")
    assert rc == 2 and err.count("\n") == 1


def test_without_rerun_says_how_to_install(
    stores: Path, run_cli: Run, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` raises ImportError
    rc, _, err = run_cli("view", stores / "ds.zarr", "--save", stores / "y.rrd")
    assert rc == 2 and "pip install 's2-pipeline[view]'" in err and err.count("\n") == 1
    assert not (stores / "y.rrd").exists()


def test_viewer_without_a_display_is_refused(
    stores: Path, run_cli: Run, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    rc, _, err = run_cli("view", stores / "ds.zarr")
    assert rc == 2 and "no display" in err and "--save OUT.rrd" in err
    assert err.count("\n") == 1


def test_viewer_gets_what_save_writes(
    stores: Path, run_cli: Run, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without --save the same log goes to the spawned viewer: here a sink to a file instead."""
    sink = stores / "spawned.rrd"
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(rerun.RecordingStream, "spawn", lambda self, **_: self.save(sink))
    rc, stdout, err = run_cli("view", stores / "ds.zarr", "--episode", 2)
    assert rc == 0, err
    assert "sent to the Rerun viewer (episode 2, 9 frames, 33 entities)" in stdout
    got = read_back(sink)
    assert len(got) == 33 and all(c["frame_index"] == list(range(9)) for c in got.values())


def test_viewer_that_does_not_start_is_one_line(
    stores: Path, run_cli: Run, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fail(self: Any, **_: Any) -> None:
        raise RuntimeError("Failed to find Rerun Viewer executable in PATH.\nmore")

    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(rerun.RecordingStream, "spawn", fail)
    rc, _, err = run_cli("view", stores / "ds.zarr")
    assert rc == 2 and "not reachable (Failed to find Rerun Viewer" in err
    assert err.count("\n") == 1


@pytest.mark.slow
def test_detections_shown_are_the_drawable_ones(stores: Path, run_cli: Run) -> None:
    """A count past K shows the K stored; a box with a NaN corner is left out, its label too."""
    import shutil

    from tests.test_hostile_view import _rewrite

    copy = stores / "odd" / "mask.zarr"
    shutil.copytree(stores / "mask.zarr", copy)
    cam = Store(copy).attrs[schema.ATTR_CAMERAS][0]
    keys = schema.detection_keys(cam)
    boxes = Store(copy).read(f"data/{keys['boxes']}").astype(np.float32)
    count = Store(copy).read(f"data/{keys['count']}")
    k = boxes.shape[1]
    assert count[0] == 2 and k >= 2
    count[0], count[1] = k + 5, -3
    boxes[0, 0, 2] = np.nan
    _rewrite(copy, {keys["count"]: count, keys["boxes"]: boxes})
    rc, _, err = run_cli("view", copy, "--save", stores / "odd" / "v.rrd")
    assert rc == 0, err
    got = read_back(stores / "odd" / "v.rrd")[f"/{cam}/rgb/detections"]
    assert [len(x) for x in got["Boxes2D:labels"][:3]] == [k - 1, 0, count[2]]
    assert got["Boxes2D:labels"][0][0].startswith("bowl ")
