"""The robosuite benchmark (benchmarks/robosuite_transfer.py): the wire protocol, the frame path
(closed loop and imported store see the same pixels), and `--quick` end to end.

The simulator tests need .venv-robosuite (scripts/robosuite_env.sh builds it: robosuite 1.4.0,
MuJoCo 2.3.7, numpy 1.26 and the OSMesa library); without it they skip, naming the script.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.robosuite_lift import protocol
from benchmarks.robosuite_lift.client import BUILD, ENV_BUILT

REPO = Path(__file__).resolve().parents[2]
needs_robosuite = pytest.mark.skipif(
    not ENV_BUILT.exists(),
    reason=f"{ENV_BUILT.parent.relative_to(REPO)} not built: run {BUILD} (about 1-3 minutes)",
)


def test_protocol_round_trips_arrays_exactly_and_refuses_other_dtypes() -> None:
    rng = np.random.default_rng(0)
    msg = {
        "frame": {
            "img": rng.integers(0, 256, (84, 84, 3), dtype=np.uint8),
            "depth": rng.random((84, 84, 1), dtype=np.float32),
            "seg": rng.integers(0, 5, (84, 84, 1)).astype(np.int32),
        },
        "success": True,
        "n": np.int64(3),
    }
    buf = io.StringIO()
    protocol.send(buf, msg)
    assert buf.getvalue().count("\n") == 1  # one line per message
    got = protocol.receive(io.StringIO(buf.getvalue()))
    assert got is not None and got["success"] is True and got["n"] == 3
    for key, arr in msg["frame"].items():  # type: ignore[attr-defined]
        assert got["frame"][key].dtype == arr.dtype and got["frame"][key].tobytes() == arr.tobytes()
    with pytest.raises(TypeError, match="object"):
        protocol.encode(np.array([None], dtype=object))
    bad = json.dumps({"a": {"__array__": True, "dtype": "object", "shape": [1], "b64": ""}})
    with pytest.raises(ValueError, match="refused"):
        protocol.receive(io.StringIO(bad + "\n"))
    short = protocol.encode(np.zeros(4, np.uint8)) | {"shape": [5]}
    with pytest.raises(ValueError):
        protocol.decode(short)
    assert protocol.receive(io.StringIO("")) is None


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One scripted demo of the training appearance, recorded by the simulator side."""
    from benchmarks.robosuite_lift.client import record

    out = tmp_path_factory.mktemp("robosuite") / "demo.hdf5"
    proc = record(out, "redwood", 1, 0, 84)
    stdout, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, stdout
    assert json.loads(stdout.strip().splitlines()[-1])["demos"] == [0]
    return out


@needs_robosuite
@pytest.mark.slow
def test_closed_loop_frames_are_the_imported_frames(recorded: Path, tmp_path: Path) -> None:
    """Episode 0 replayed in the closed-loop server with the recorded actions shows, pixel for
    pixel, the frames, depth and class ids that `s2 import hdf5` stored (same camera, size,
    flip); a recorded state rendered again does too; and the stored frames are upright, MuJoCo's
    bottom-up render flipped."""
    import h5py

    from benchmarks.robosuite_lift.client import Simulator
    from pipeline.config import Hdf5SourceConfig
    from pipeline.sources.hdf5 import import_hdf5
    from pipeline.store import Store

    imported = tmp_path / "imported.zarr"
    import_hdf5(Hdf5SourceConfig(kind="hdf5", path=str(recorded)), imported)
    store = Store(imported, "imported")
    keys = ["agentview_image", "agentview_depth", "agentview_segmentation_class"]
    ep = store.episode(0, keys)
    with h5py.File(recorded) as f:
        actions = f["data/demo_1/actions"][:4]
        states = f["data/demo_1/states"][:]
    assert ep["agentview_image"].shape[1:] == (84, 84, 3)
    with Simulator(84, 10, tmp_path / "sim.log") as sim:
        reply = sim.request({"op": "reset", "appearance": "redwood", "seeds": [0]})
        served = [reply["frames"][0]]
        for a in actions[:3]:
            served.append(sim.request({"op": "step", "actions": {"0": a}})["results"]["0"]["frame"])
        for t, frame in enumerate(served):
            for key in keys:
                stored = np.asarray(ep[key][t])
                got = frame[key].reshape(stored.shape)
                assert got.tobytes() == stored.astype(got.dtype).tobytes(), (t, key)
        again = sim.request({"op": "render_state", "state": states[5]})
    stored5 = np.asarray(ep["agentview_image"][5])
    rerendered, raw = again["frame"]["agentview_image"], again["raw_image"]
    assert rerendered.tobytes() == raw[::-1].tobytes()  # the frames are MuJoCo's render flipped
    assert rerendered.tobytes() != raw.tobytes()
    # A recorded state rendered again (robomimic's states-to-obs way) is the same picture but
    # not the same bytes: after a step MuJoCo's body poses lag the state by one substep, and the
    # live observation (what the store and the closed loop both hold) shows those poses; a bare
    # `sim.forward()` after a step changes the same ~5% of pixels (5.1% at step 5 of episode 0).
    differ = np.any(rerendered != stored5, axis=-1).mean()
    assert 0 < differ < 0.15, differ
    # Upright: the table (class 0, bright) fills the bottom rows, the robot (class 2) is above.
    seg = ep["agentview_segmentation_class"][5].reshape(84, 84)
    rows = np.nonzero(seg == 2)[0]
    assert rows.mean() < 42, "the robot should be in the upper half of an upright frame"


@needs_robosuite
@pytest.mark.slow
def test_quick_benchmark_runs_the_whole_chain(tmp_path: Path) -> None:
    """`benchmarks/robosuite_transfer.py --quick` as a user runs it: records, imports, trains
    RGB and S², runs both in robosuite on four appearances, writes its table and metrics."""
    out = tmp_path / "metrics.json"
    cmd = [sys.executable, str(REPO / "benchmarks/robosuite_transfer.py"), "--quick"]
    cmd += ["--workdir", str(tmp_path / "work"), "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "QUICK RUN" in proc.stdout and "95% CI" in proc.stdout
    metrics = json.loads(out.read_text())
    assert set(metrics["policies"]) == {"rgb", "s2"}
    details = json.loads((tmp_path / "work/results.json").read_text())
    closed = details["results"]["s2"]["closed_loop"]
    assert set(closed) == {"redwood", "greenwood", "blue", "dark_table"}
    assert all(c["episodes"] == 1 and 1 <= c["mean_steps"] <= 25 for c in closed.values())
    assert len(details["seeds"]["train_demos"]) == 3


@needs_robosuite
@pytest.mark.slow
def test_an_appearance_changes_the_pixels_and_nothing_else(recorded: Path, tmp_path: Path) -> None:
    """Episode 0 in `dark_table` (another table colour, robosuite's cube): the same states,
    actions, depth and class ids as in `redwood`, other RGB pixels (`_load_model` kept it)."""
    import h5py

    from benchmarks.robosuite_lift.client import record

    other = tmp_path / "dark_table.hdf5"
    proc = record(other, "dark_table", 1, 0, 84)
    proc.communicate(timeout=600)
    assert proc.returncode == 0
    with h5py.File(recorded) as a, h5py.File(other) as b:
        da, db = a["data/demo_1"], b["data/demo_1"]
        for key in ("states", "actions", "obs/agentview_depth", "obs/agentview_segmentation_class"):
            assert np.array_equal(da[key][:], db[key][:]), key
        ia, ib = da["obs/agentview_image"][0], db["obs/agentview_image"][0]
        table = da["obs/agentview_segmentation_class"][0, ..., 0] == 0
        changed = np.any(ia != ib, axis=-1)
        assert changed[table].mean() > 0.5  # most table pixels changed colour
        kwargs = json.loads(b["data"].attrs["env_args"])["env_kwargs"]
        assert kwargs["appearance"] == "dark_table"
        assert kwargs["segmentation_classes"]["class"]["1"] == "cube"
