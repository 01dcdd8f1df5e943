"""Stopping a writer: Ctrl-C, SIGTERM, SIGHUP and kill -9 at several moments, two writers on
one output, and a full disk. Afterwards nothing looks complete that is not, nothing is left
beside the output (but after kill -9, what the next writer removes), the hashing child is
gone, and a rerun is byte-identical to an undisturbed run.

The moments are made exact with SIGSTOP: the writer is frozen once its lock file, its partial
folder or its first shard exists, the signal is sent, and it is let go with SIGCONT.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import psutil
import pytest

from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.store import Store
from pipeline.store.locks import lock_path
from tests.trees import tree_bytes

S2 = [sys.executable, "-m", "pipeline.cli"]


@pytest.fixture(scope="module")
def big_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Large enough that an import takes a moment: 6 demos of 40 steps, three 128x128 cameras."""
    path = tmp_path_factory.mktemp("signals") / "big.hdf5"
    write_sample_hdf5(path, demos=6, seed=5, frames=40)
    return path


@pytest.fixture(scope="module")
def undisturbed(big_h5: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "out.zarr"
    subprocess.run([*S2, "import", "hdf5", big_h5, out], check=True, capture_output=True)
    return out


def _env(tmp: Path) -> dict[str, str]:
    return {**os.environ, "S2_CACHE_DIR": str(tmp / "cache"), "TQDM_DISABLE": "1"}


def _wait(what: Callable[[], bool], proc: subprocess.Popen[bytes], timeout: float = 60) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if what():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    return False


MOMENTS: dict[str, Callable[[Path], bool]] = {
    "locked": lambda out: lock_path(out).exists(),
    "writing": lambda out: any(out.parent.glob(f".{out.name}.partial-*/data")),
    "shards": lambda out: any(out.parent.glob(f".{out.name}.partial-*/data/*/c/*")),
}


def _stopped_at(moment: str, src: Path, out: Path) -> subprocess.Popen[bytes] | None:
    """Start an import and freeze it (SIGSTOP) at `moment`; None if it finished first."""
    proc = subprocess.Popen(
        [*S2, "import", "hdf5", src, out],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=_env(out.parent),
    )
    if not _wait(lambda: MOMENTS[moment](out), proc):
        proc.communicate()
        return None
    proc.send_signal(signal.SIGSTOP)
    return proc


def _interrupt(case: tuple[str, signal.Signals], src: Path, root: Path) -> dict[str, object]:
    moment, sig = case
    out = root / f"{moment}-{sig.name}" / "out.zarr"
    out.parent.mkdir(parents=True)
    proc = _stopped_at(moment, src, out)
    if proc is None:
        return {"case": case, "skipped": True}
    children = psutil.Process(proc.pid).children(recursive=True)
    proc.send_signal(sig)
    if sig != signal.SIGKILL:
        proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    gone = psutil.wait_procs(children, timeout=5)[1] == []
    return {
        "case": case,
        "rc": proc.returncode,
        "err": err.decode(),
        "out": out,
        "left": sorted(p.name for p in out.parent.iterdir() if p.name != "cache"),
        "children_gone": gone,
    }


@pytest.mark.slow  # a signal at every moment of a run: tens of runs
def test_signals_at_every_moment_leave_nothing_and_a_rerun_is_identical(
    big_h5: Path, undisturbed: Path, tmp_path: Path
) -> None:
    cases = [
        (m, s)
        for m in MOMENTS
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGKILL)
    ]
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda c: _interrupt(c, big_h5, tmp_path), cases))
    ran = [r for r in results if not r.get("skipped")]
    assert len(ran) >= len(cases) - 2, results  # a moment can pass before it is seen, rarely
    want = tree_bytes(undisturbed)
    for r in ran:
        moment, sig = r["case"]  # type: ignore[misc]
        out: Path = r["out"]  # type: ignore[assignment]
        assert not out.exists(), r  # nothing that looks complete
        assert r["children_gone"], r  # the hashing child died with its parent
        if sig == signal.SIGKILL:
            assert r["rc"] == -signal.SIGKILL
            assert all(n.startswith(".out.zarr.") for n in r["left"]), r  # type: ignore[union-attr]
        else:
            assert r["rc"] == 128 + sig, r
            err = str(r["err"]).strip().splitlines()
            assert err[-1] == f"s2: interrupted ({sig.name}); no partial output is left", r
            assert "Traceback" not in str(r["err"]) and r["left"] == [], r
        # The rerun, no --force needed: what the killed run left is removed, and the store is
        # byte for byte the undisturbed run's.
        rerun = subprocess.run(
            [*S2, "import", "hdf5", big_h5, out], capture_output=True, env=_env(out.parent)
        )
        assert rerun.returncode == 0, rerun.stderr
        assert tree_bytes(out) == want, f"{moment} {sig.name}: rerun differs"
        assert sorted(p.name for p in out.parent.iterdir() if p.name != "cache") == ["out.zarr"]


@pytest.mark.slow
def test_two_writers_on_one_output(big_h5: Path, undisturbed: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.zarr"
    first = _stopped_at("writing", big_h5, out)
    assert first is not None
    second = subprocess.run(
        [*S2, "import", "hdf5", big_h5, out, "--force"], capture_output=True, env=_env(tmp_path)
    )
    first.send_signal(signal.SIGCONT)
    first.communicate(timeout=60)
    err = second.stderr.decode().strip().splitlines()
    assert second.returncode == 2 and first.returncode == 0
    assert f"another s2 process is writing it (pid {first.pid} on host " in err[-1]
    assert tree_bytes(out) == tree_bytes(undisturbed)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "cache") == ["out.zarr"]


@pytest.mark.slow
def test_force_under_a_reader(big_h5: Path, undisturbed: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.zarr"
    shutil.copytree(undisturbed, out)
    reader = Store(out)
    first = reader.episode(0, ["action"])["action"]
    other = tmp_path / "other.hdf5"
    write_sample_hdf5(other, demos=6, seed=9, frames=40)
    done = subprocess.run(
        [*S2, "import", "hdf5", other, out, "--force"], capture_output=True, env=_env(tmp_path)
    )
    assert done.returncode == 0, done.stderr
    with pytest.raises(Exception, match=r"was replaced while being read .* open it again"):
        reader.episode(0, ["action"])
    assert Store(out).episode(0, ["action"])["action"].shape == first.shape


@pytest.mark.slow
def test_the_hashing_child_dies_with_its_parent(tmp_path: Path) -> None:
    fifo = tmp_path / "never-ending"
    os.mkfifo(fifo)  # opening it blocks: the child hashes forever
    script = (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from pipeline.sources.digest import BackgroundDigests\n"
        f"d = BackgroundDigests([Path({str(fifo)!r})], 'x')\n"
        "print(d.proc.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, env=_env(tmp_path), text=True
    )
    assert parent.stdout is not None
    child = psutil.Process(int(parent.stdout.readline()))
    parent.kill()
    parent.wait()
    child.wait(timeout=5)  # raises psutil.TimeoutExpired if it outlives its parent


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the swallow
def test_ctrl_c_swallowed_by_a_finaliser_still_stops_the_import(
    sample_h5: Path, tmp_path: Path, run_cli, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A signal that arrives inside a __del__ is printed and swallowed by Python; the import
    must stop anyway (before, it printed a traceback and finished with exit 0)."""
    from pipeline.sources.hdf5 import importer

    class Finaliser:
        def __del__(self) -> None:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)  # the handler runs here, inside __del__

    original = importer._write_demo

    def write_demo(*args: object, **kwargs: object) -> None:
        Finaliser()  # dropped at once
        original(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(importer, "_write_demo", write_demo)
    out = tmp_path / "out.zarr"
    rc, _, err = run_cli("import", "hdf5", sample_h5, out)
    assert rc == 130 and err.strip().endswith("s2: interrupted (SIGINT); no partial output is left")
    assert [p.name for p in tmp_path.iterdir() if p.name != "cache"] == []


def _can_mount_tmpfs() -> bool:
    if not shutil.which("unshare"):
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
        capture_output=True,
    )
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="cannot mount a small tmpfs (unshare -rm)")
@pytest.mark.parametrize("size", ["0", "8k", "300k"])
@pytest.mark.slow
def test_a_full_disk_leaves_nothing(big_h5: Path, tmp_path: Path, size: str) -> None:
    """A real full disk: a tmpfs of a few kB mounted in a private mount namespace."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mount = (
        f"mount -t tmpfs -o size={size},nr_inodes=64 tmpfs {disk}"
        if size != "0"
        else (f"mount -t tmpfs -o size=4k tmpfs {disk} && head -c 4096 /dev/zero > {disk}/filler")
    )
    cmd = " ".join([*S2, "import", "hdf5", str(big_h5), f"{disk}/out.zarr"])
    listing = f"echo LEFT; ls -A {disk}"
    run = subprocess.run(
        ["unshare", "-rm", "sh", "-c", f"{mount} && {cmd}; echo RC $?; {listing}"],
        capture_output=True,
        env=_env(tmp_path),
        text=True,
    )
    rc = int(run.stdout.split("RC ")[1].split()[0])
    left = run.stdout.split("LEFT")[1].split()
    err = run.stderr.strip().splitlines()
    assert rc == 2 and "no space left on the device" in err[-1], run.stderr
    assert "Traceback" not in run.stderr
    assert [n for n in left if n != "filler"] == [], left
