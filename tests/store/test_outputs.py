"""The output rules (pipeline/outputs.py): what --force may replace, inputs never touched, one
writer per output, stale partial folders, readers of a replaced store.

Each rule is tried through the commands that write: `s2 import hdf5`, `s2 import bags`, the
sample writers and `StoreWriter` (what the derived stages use).
"""

from __future__ import annotations

import hashlib
import os
import socket
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline import schema
from pipeline.errors import StoreError
from pipeline.samples.bags import write_sample_bags
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.store import Store, StoreWriter
from pipeline.store.locks import lock_path
from pipeline.store.outputs import claim_output


def _sha(path: Path) -> str:
    if path.is_file():
        return hashlib.sha256(path.read_bytes()).hexdigest()
    return hashlib.sha256(
        b"".join(p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file())
    ).hexdigest()


def _clean(folder: Path) -> list[str]:
    """Hidden leftovers of writers: partial stores, locks, replaced stores."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _store(path: Path, frames: int = 3, *, force: bool = False) -> None:
    with StoreWriter(path, "imported", force=force) as w:
        w.write_episode({"action": np.arange(frames * 2, dtype=np.float32).reshape(frames, 2)})
        w.commit(schema.provenance(params={}, source={}))


def test_an_input_is_never_an_output(sample_h5: Path, tmp_path: Path, run_cli) -> None:
    src = tmp_path / "a.hdf5"
    src.write_bytes(sample_h5.read_bytes())
    before = _sha(src)
    rc, _, err = run_cli("import", "hdf5", src, src, "--force")
    assert rc == 2 and err.strip().endswith(
        f"{src}: is the input {src}; write the output elsewhere"
    )
    bags = tmp_path / "bags"
    write_sample_bags(bags, episodes=1)
    kept = _sha(bags)
    topics = ["--fps", "5", "--image-topic", "/camera/color/image_raw", "--action-topic", "/x"]
    for out, rule in [
        (bags, "is the input"),
        (bags / "out.zarr", "lies inside the input"),
        (tmp_path, "contains the input"),
    ]:
        rc, _, err = run_cli("import", "bags", bags, out, *topics, "--force")
        assert rc == 2 and rule in err and err.count("\n") == 1, err
    link = tmp_path / "link.zarr"
    link.symlink_to(bags / "episode_0.bag")
    rc, _, err = run_cli("import", "bags", bags, link, *topics, "--force")
    assert rc == 2 and "lies inside the input" in err
    assert _sha(src) == before and _sha(bags) == kept
    with pytest.raises(StoreError, match="is the input"):
        StoreWriter(tmp_path / "s.zarr", "depth", inputs=[tmp_path / "s.zarr"])


@pytest.mark.slow
def test_force_replaces_only_what_s2_wrote(sample_h5: Path, tmp_path: Path, run_cli) -> None:
    out = tmp_path / "out.zarr"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    (mine / "data").mkdir()
    plain = tmp_path / "notes.txt"
    plain.write_text("a plain file")
    foreign = tmp_path / "foreign.zarr"
    foreign.mkdir()
    (foreign / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group"}')
    for target, what in [
        (mine, "a folder holding data/, thesis.tex"),
        (plain, "a file of 12 bytes"),
        (foreign, "a zarr store not written by s2-pipeline"),
    ]:
        rc, _, err = run_cli("import", "hdf5", sample_h5, target, "--force")
        assert rc == 2 and what in err and "remove it yourself" in err, err
    assert (mine / "thesis.tex").read_text() == "years of work" and plain.exists()
    link = tmp_path / "link.zarr"
    link.symlink_to(mine)
    rc, _, err = run_cli("import", "hdf5", sample_h5, link, "--force")
    assert rc == 2 and "a symbolic link to" in err and "did not write" in err
    # What s2 wrote is replaced; nothing is left beside it.
    assert run_cli("import", "hdf5", sample_h5, out)[0] == 0
    rc, _, err = run_cli("import", "hdf5", sample_h5, out)
    assert rc == 2 and "already exists; pass --force" in err
    assert run_cli("import", "hdf5", sample_h5, out, "--force")[0] == 0
    # A link to a store of ours is replaced as a link: its target stays as it was.
    target = tmp_path / "target.zarr"
    _store(target)
    kept = _sha(target)
    ours = tmp_path / "ours.zarr"
    ours.symlink_to(target)
    assert run_cli("import", "hdf5", sample_h5, ours, "--force")[0] == 0
    assert not ours.is_symlink() and Store(ours).n_episodes == 3 and _sha(target) == kept
    dangling = tmp_path / "dangling.zarr"
    dangling.symlink_to(tmp_path / "gone")
    assert run_cli("import", "hdf5", sample_h5, dangling, "--force")[0] == 0
    empty = tmp_path / "empty.zarr"
    empty.mkdir()
    assert run_cli("import", "hdf5", sample_h5, empty)[0] == 0  # an empty folder holds nothing
    assert _clean(tmp_path) == []


def test_sample_writers_follow_the_rules(tmp_path: Path) -> None:
    theirs = tmp_path / "theirs.hdf5"
    with h5py.File(theirs, "w") as f:
        f["x"] = [1]
    with pytest.raises(StoreError, match="only a sample file written by s2-pipeline"):
        write_sample_hdf5(theirs, demos=1, frames=2, force=True)
    ours = write_sample_hdf5(tmp_path / "ours.hdf5", demos=1, frames=2)
    write_sample_hdf5(ours, demos=2, frames=2, force=True)
    with h5py.File(ours) as f:
        assert sorted(f["data"]) == ["demo_1", "demo_2"]
    assert _clean(tmp_path) == []


def test_one_writer_per_output(tmp_path: Path) -> None:
    out = tmp_path / "x.zarr"
    with claim_output(out) as claim:
        claim.tmp.mkdir()  # a live writer's partial folder
        with pytest.raises(StoreError) as info:
            StoreWriter(out, "imported")
        assert f"pid {os.getpid()} on host {socket.gethostname()}, since " in str(info.value)
        assert claim.tmp.exists()  # a live writer's partial is left alone
    assert not claim.tmp.exists() and not lock_path(out).exists()
    # A killed writer's leftovers (its lock is free): removed by the next writer.
    (tmp_path / ".x.zarr.partial-deadbeef").mkdir()
    (tmp_path / ".x.zarr.old-deadbeef").mkdir()
    lock_path(out).write_text('{"pid": 1, "host": "gone"}')
    _store(out)
    assert _clean(tmp_path) == [] and Store(out).n_frames == 3


def test_commit_rechecks_the_output(tmp_path: Path) -> None:
    out = tmp_path / "x.zarr"
    with pytest.raises(StoreError, match="already exists"), StoreWriter(out, "imported") as w:
        w.write_episode({"action": np.zeros((2, 2), np.float32)})
        out.mkdir()
        (out / "keep.txt").write_text("appeared while writing")
        w.commit(schema.provenance(params={}, source={}))
    assert (out / "keep.txt").read_text() == "appeared while writing"
    assert _clean(tmp_path) == []


def test_a_reader_of_a_replaced_store_is_told_never_mixed(tmp_path: Path) -> None:
    out = tmp_path / "x.zarr"
    old = np.arange(40 * 3, dtype=np.float32).reshape(40, 3)
    with StoreWriter(out, "imported") as w:
        for i in range(4):
            w.write_episode({"action": old[i * 10 : (i + 1) * 10]})
        w.commit(schema.provenance(params={"v": 1}, source={}))
    reader = Store(out)
    np.testing.assert_array_equal(reader.episode(1, ["action"])["action"], old[10:20])
    seen: list[str] = []
    stop = threading.Event()

    def read() -> None:
        while not stop.is_set():
            for i in range(4):
                try:
                    got = reader.episode(i, ["action"])["action"]
                except StoreError as exc:
                    seen.append(str(exc))
                    return
                if not np.array_equal(got, old[i * 10 : (i + 1) * 10]):
                    seen.append("MIXED")
                    return

    thread = threading.Thread(target=read)
    thread.start()
    with StoreWriter(out, "imported", force=True) as w:  # other content, same shape
        for _ in range(4):
            w.write_episode({"action": -np.ones((10, 3), np.float32)})
        w.commit(schema.provenance(params={"v": 2}, source={}))
    thread.join(timeout=10)
    stop.set()
    new = Store(out)
    assert seen and seen[0] != "MIXED", seen
    assert f"was replaced while being read (it was generation {reader.generation}" in seen[0]
    assert f"generation {new.generation}" in seen[0] and new.generation != reader.generation
    with pytest.raises(StoreError, match="was replaced while being read"):
        reader.episode(0, ["action"])
    assert _clean(tmp_path) == []


def test_a_reader_removes_a_dead_writers_leftovers_never_a_live_ones(tmp_path: Path) -> None:
    """`Store` sweeps its folder: a dead writer's lock (free) and partials go, its neighbours'
    too; a live writer's (lock held) stay, and so does a lock file that is not one of ours."""
    out, other = tmp_path / "x.zarr", tmp_path / "y.zarr"
    _store(out)
    for name in (".x.zarr.partial-deadbeef", ".y.zarr.partial-0badf00d"):
        (tmp_path / name).mkdir()
    lock_path(out).write_text('{"pid": 999999, "host": "lab-3", "since": "x", "command": "s2"}')
    lock_path(other).write_text("")  # killed before it wrote its note
    (tmp_path / ".notes.lock").write_text("another tool's lock file")
    with claim_output(tmp_path / "z.zarr") as live:
        live.tmp.mkdir()
        Store(out)
        assert _clean(tmp_path) == sorted([".notes.lock", live.tmp.name, ".z.zarr.lock"])
    assert _clean(tmp_path) == [".notes.lock"]


def test_leftover_names_are_ignored_by_git_once(tmp_path: Path) -> None:
    import subprocess

    from pipeline.store.leftovers import LEFTOVER_PATTERNS

    repo = tmp_path / "repo"
    (repo / "data").mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    (repo / "data" / ".gitignore").write_text("/other.zarr")  # DVC's line, no newline
    for _ in range(2):
        _store(repo / "data" / "x.zarr", force=True)
    lines = (repo / "data" / ".gitignore").read_text().splitlines()
    assert lines[0] == "/other.zarr" and lines[2:] == list(LEFTOVER_PATTERNS)  # once
    # Covered already (a parent's rules): nothing written; outside a work tree neither.
    (repo / ".gitignore").write_text("\n".join(LEFTOVER_PATTERNS) + "\n")
    (repo / "more").mkdir()
    _store(repo / "more" / "y.zarr")
    _store(tmp_path / "z.zarr")
    assert not (repo / "more" / ".gitignore").exists() and not (tmp_path / ".gitignore").exists()


def test_writing_errors_name_the_output_not_the_partial(tmp_path: Path) -> None:
    import errno as errnos

    from pipeline.store.outputs import writing_failed

    out, tmp = tmp_path / "x.zarr", tmp_path / ".x.zarr.partial-1234abcd"
    inner = tmp / "data" / "zarr.0123456789abcdef0123456789abcdef.partial"
    exc = OSError(errnos.ENOSPC, "No space left on device", str(inner))
    assert str(writing_failed(out, exc, tmp)) == (
        f"{out}: writing data/zarr.json failed: no space left on the device; free some space "
        "and run again"
    )
    assert "partial" not in str(writing_failed(out, OSError(errnos.EDQUOT, "q", str(tmp)), tmp))
