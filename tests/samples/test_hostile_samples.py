"""`s2 sample` with numbers out of range, and with the disk filling up while it writes.

Out of range (generated past each end of every bounded option: demos, episodes, frames, seeds,
sizes): refused in one line naming the option and its range, nothing written, no wait. A full
disk: the real commands run with a file size limit (RLIMIT_FSIZE, SIGXFSZ ignored: each write
past it fails with EFBIG) at sizes spread over the output's own, and on a small tmpfs where
the unshare tool allows (a real ENOSPC); each either writes the whole sample or refuses in one
line naming the file it was writing, leaving nothing behind.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from pipeline.config import SampleBagsConfig, SampleHdf5Config
from pipeline.samples.bags import MARKER
from tests.conftest import REPO
from tests.fuzz import Pool, Tally, cli_job, verdict

BOUNDS = {
    ("hdf5", "--demos"): SampleHdf5Config.__dataclass_fields__["demos"].metadata["range"],
    ("hdf5", "--frames"): SampleHdf5Config.__dataclass_fields__["frames"].metadata["range"],
    ("hdf5", "--seed"): SampleHdf5Config.__dataclass_fields__["seed"].metadata["range"],
    ("hdf5", "--size"): SampleHdf5Config.__dataclass_fields__["size"].metadata["range"],
    ("bags", "--episodes"): SampleBagsConfig.__dataclass_fields__["episodes"].metadata["range"],
    ("bags", "--seed"): SampleBagsConfig.__dataclass_fields__["seed"].metadata["range"],
}
SMALL = {"hdf5": ["--demos", "1", "--frames", "3"], "bags": ["--episodes", "1"]}


def test_sample_numbers_out_of_range(fuzz_pool: Pool, tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    variants: dict[str, tuple[str, list[str]]] = {}
    for (kind, option), (low, high) in BOUNDS.items():
        outside = [
            low - 1,
            high + 1,
            low - int(rng.integers(2, 10**6)),
            high + int(rng.integers(2, 10**12)),
            -(2**63),
            2**64,
        ]
        for i, value in enumerate(outside):
            variants[f"{kind}{option}{i}"] = (kind, [option, str(value)])
    results = fuzz_pool.map(
        [
            cli_job("sample", kind, tmp_path / name / "out", *SMALL[kind], *args)
            for name, (kind, args) in variants.items()
        ]
    )
    tally = Tally("samples")
    for (name, (kind, args)), result in zip(variants.items(), results, strict=True):
        got = verdict(result, tmp_path / name / "out")
        if (tmp_path / name).exists():  # refused before anything is made, its folder included
            got = "leftovers"
        last = result.get("stderr", "").strip().splitlines()[-1:] or [""]
        low, high = BOUNDS[kind, args[0]]
        named = f"{args[0]} is {args[1]}; it must be between {low} and {high}" in last[0]
        tally.add(name, got if got != "refused" or named else "bad exit", result)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] == len(variants) >= 30
    # The ends themselves are in range.
    edge = tmp_path / "edge.hdf5"
    results = fuzz_pool.map(
        [
            cli_job("sample", "hdf5", edge, "--demos", "1", "--frames", "1", "--seed", 2**31 - 1),
            cli_job("sample", "bags", tmp_path / "edge", "--episodes", "1", "--seed", 2**31 - 1),
        ]
    )
    assert [r["rc"] for r in results] == [0, 0], results
    with h5py.File(edge) as f:
        assert list(f["data"]) == ["demo_1"] and len(f["data/demo_1/actions"]) == 1
    assert sorted(p.name for p in (tmp_path / "edge").iterdir()) == [MARKER, "episode_0.bag"]


# `s2` with SIGXFSZ ignored and RLIMIT_FSIZE set by the process itself, before the command runs:
# a `preexec_fn` would run Python between fork and exec, which can deadlock when the test
# process has other threads (this test runs two at once), and Popen then waits forever.
_LIMITED = (
    "import resource, runpy, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
    "n = int(sys.argv.pop(1)); "
    "n < 0 or resource.setrlimit(resource.RLIMIT_FSIZE, (n, resource.RLIM_INFINITY)); "
    "runpy.run_module('pipeline.cli', run_name='__main__', alter_sys=True)"
)


def _run(argv: Sequence[str | Path], limit: int | None = None, mount: Path | None = None) -> Any:
    """`s2 ARGV` as a process; with `limit`, no file it writes may grow past that many bytes
    (SIGXFSZ ignored, so the write fails with EFBIG instead of killing it); with `mount`, on a
    tmpfs of `limit` KiB mounted there (a namespace of its own), whose files it lists after."""
    if mount is not None:
        cmd = [sys.executable, "-m", "pipeline.cli", *map(str, argv)]
        script = (
            f"mount -t tmpfs -o size={limit}k tmpfs {mount} && {' '.join(cmd)}; rc=$?; "
            f"echo {LISTING}; ls -A {mount}; exit $rc"
        )
        cmd = ["unshare", "-rm", "sh", "-c", script]
    else:
        size = -1 if limit is None else limit
        cmd = [sys.executable, "-c", _LIMITED, str(size), *map(str, argv)]
    try:
        res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return {"hang": True}
    left = res.stdout.split(LISTING, 1)[1].split() if LISTING in res.stdout else []
    return {"rc": res.returncode, "stderr": res.stderr, "traceback": None, "left": left}


LISTING = "@@left-on-the-tmpfs"


def _sizes(out: Path) -> list[int]:
    files = [out] if out.is_file() else [p for p in out.rglob("*") if p.is_file()]
    return sorted(p.stat().st_size for p in files)


KINDS: dict[str, tuple[list[str], str]] = {
    "bags": (["--episodes", "3"], "the sample bag"),
    "hdf5": (["--demos", "2", "--frames", "8"], "the sample file"),
}


def _judge_full(
    tally: Tally, name: str, kind: str, out: Path, result: dict[str, Any], why: str
) -> None:
    got = verdict(result, out)
    if got == "refused":
        line = result["stderr"].strip().splitlines()[-1]
        names_file = line.startswith(f"s2: error: {out}") and f"cannot write {KINDS[kind][1]}" in (
            line if kind == "hdf5" else line.replace("the folder's note", "the sample bag")
        )
        if not (names_file and why in line):
            got = "bad exit"
    tally.add(name, got, result)


@pytest.mark.slow  # ~30 processes, each writing a sample
@pytest.mark.parametrize("kind", ["bags", "hdf5"])
def test_file_size_limit_while_writing(kind: str, tmp_path: Path) -> None:
    args, _ = KINDS[kind]
    whole = tmp_path / f"whole.{kind}"
    assert _run(["sample", kind, whole, *args])["rc"] == 0
    biggest = _sizes(whole)[-1]
    rng = np.random.default_rng(7)
    limits = sorted({0, 1, 512, 4096, *rng.integers(8192, biggest, 12).tolist()})
    limits += [biggest + 1]  # nothing is cut: the whole sample
    runs: list[tuple[str, Path, Callable[[], Any]]] = []
    for limit in limits:
        out = tmp_path / f"limit{limit}" / f"out.{kind}"
        out.parent.mkdir()
        runs.append(
            (
                f"{kind}-fsize{limit}",
                out,
                lambda o=out, n=limit: _run(["sample", kind, o, *args], n),
            )
        )
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda r: r[2](), runs))
    tally = Tally("samples")
    for (name, out, _), result in zip(runs, results, strict=True):
        _judge_full(tally, name, kind, out, result, "file too large")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 12 and tally.counts["exact imports"] == 1
    assert _sizes(runs[-1][1]) == _sizes(whole)


def _can_mount_tmpfs() -> bool:
    if not shutil.which("unshare"):
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
        capture_output=True,
    )
    return probe.returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(not _can_mount_tmpfs(), reason="cannot mount a tmpfs (unshare -rm)")
@pytest.mark.parametrize("kind", ["bags", "hdf5"])
def test_full_disk_while_writing(kind: str, tmp_path: Path) -> None:
    """A tmpfs of a few sizes under the output: the disk really fills (ENOSPC)."""
    args, _ = KINDS[kind]
    tally = Tally("samples")
    for size in (16, 200, 700, 1500):
        disk = tmp_path / f"disk{size}"
        disk.mkdir()
        out = disk / f"out.{kind}"
        result = _run(["sample", kind, out, *args], limit=size, mount=disk)
        _judge_full(tally, f"{kind}-tmpfs{size}k", kind, out, result, "no space left on the device")
        # What the run left on the tmpfs, listed before it went away: the whole sample or none.
        left = set(result.get("left", [])) - ({out.name} if result.get("rc") == 0 else set())
        if left:
            tally.add(f"{kind}-tmpfs{size}k left", "leftovers", {"stderr": str(sorted(left))})
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 3
