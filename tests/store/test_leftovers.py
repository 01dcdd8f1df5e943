"""What a killed writer leaves: never shown by `git status`, removed by the next s2 process.

A writer killed with kill -9 leaves its hidden partial output and its lock file beside the
output; when DVC then restores the output from its run-cache, nothing of this project runs.
So the output's folder ignores those names from the moment the lock is taken (a `.gitignore`
block, `leftovers.ignore_leftovers`), and whichever s2 process opens the output next, a reader
(`Store`) or a writer, removes them when no live process holds the lock (`sweep_leftovers`).

Variants: four writers (import, depth, the two sample writers) killed at generated moments
(after the partial holds k files, or after t ms) in a git work tree; then `git status` must
show no leftover, and a later command (a reader, or the writer again) must leave none on disk.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from fnmatch import fnmatch
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.store.leftovers import LEFTOVER_PATTERNS
from tests.dvc_repo import dvc, edit_params, make_dvc_repo, ran
from tests.fuzz import Pool, Tally, cli_job, leftovers, verdict

REPO = Path(__file__).resolve().parents[2]


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=repo, capture_output=True, text=True, check=True
    ).stdout


def _shown(repo: Path) -> list[str]:
    """What `git status` shows of the leftovers: partial outputs, locks, replaced outputs."""
    lines = _git(repo, "status", "--porcelain", "--untracked-files=all").splitlines()
    return [
        ln
        for ln in lines
        if any(fnmatch(p, pat) for p in ln[3:].split("/") for pat in LEFTOVER_PATTERNS)
    ]


def _kill_when(argv: list[str], out: Path, files: int, after: float) -> str:
    """Run `s2 ARGV`; kill -9 it once its partial holds `files` files or `after` seconds
    passed since the partial appeared. Returns what happened: killed, or finished first."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "TQDM_DISABLE": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *argv],
        cwd=out.parent,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    seen = None
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        parts = list(out.parent.glob(f".{out.name}.partial-*"))
        if parts and seen is None:
            seen = time.monotonic()
        n = sum(1 for p in parts for q in ([p] if p.is_file() else p.rglob("*")) if q.is_file())
        if parts and (n >= files or time.monotonic() - seen >= after):
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return "killed"
        time.sleep(0.003)
    proc.wait()
    return "finished"


@pytest.fixture(scope="module")
def big(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("leftovers")
    src = write_sample_hdf5(root / "big.hdf5", demos=3, seed=2, frames=40, size=96)
    imported = root / "big.zarr"
    assert main(["import", "hdf5", str(src), str(imported)]) == 0
    return {"hdf5": src, "imported": imported}


@pytest.mark.slow  # twenty real processes killed: about a minute on two cores
def test_killed_writers_leave_nothing_git_shows(
    big: dict[str, Path], tmp_path: Path, fuzz_pool: Pool
) -> None:
    repo = tmp_path / "repo"
    (repo / "data").mkdir(parents=True)
    _git(repo, "init", "-q")
    writers: dict[str, tuple[str, Callable[[Path], list[str]], bool]] = {
        # name -> (output name, argv for an output, whether `Store` can read it)
        "import": ("i.zarr", lambda o: ["import", "hdf5", str(big["hdf5"]), str(o)], True),
        "depth": (
            "d.zarr",
            lambda o: [
                "depth",
                str(big["imported"]),
                str(o),
                "--local",
                "--method",
                "ground_truth",
            ],
            True,
        ),
        "sample-hdf5": (
            "s.hdf5",
            lambda o: ["sample", "hdf5", str(o), "--demos", "2", "--frames", "30"],
            False,
        ),
        "sample-bags": ("b", lambda o: ["sample", "bags", str(o), "--episodes", "2"], False),
    }
    rng = np.random.default_rng(41)
    tally = Tally("leftovers")
    later, outs, names = [], [], []
    for name, (leaf, argv, readable) in writers.items():
        for i in range(5):
            out = repo / "data" / f"{i}-{leaf}"
            files, after = int(rng.integers(1, 12)), float(rng.uniform(0.0, 0.6))
            if i == 1:  # an output there already: the killed run was replacing it
                assert main([*argv(out)]) == 0
            run = _kill_when([*argv(out), *(["--force"] if i == 1 else [])], out, files, after)
            label = f"{name}/{i}-k{files}-t{after:.2f}-{run}"
            tally.counts[run] += 1
            if shown := _shown(repo):
                tally.failures.append(f"{label}: git status shows {shown}")
            names.append(label)
            outs.append(out)
            # The next s2 process to open it: a reader where one reads it, else the writer.
            if readable and i % 3 != 2:
                later.append(cli_job("inspect", out))
            else:
                later.append(cli_job(*argv(out), "--force"))
    results = fuzz_pool.map(later)
    for label, out, job, result in zip(names, outs, later, results, strict=True):
        kind = verdict(result, None)
        wrote = job["argv"][0] != "inspect"
        if kind == "refused" and not wrote and not os.path.lexists(out):
            kind = "imported"  # `s2 inspect` of an output the first killed run never made
        tally.add(label, kind, result)
        if left := leftovers(out, True):
            tally.failures.append(f"{label}: {job['argv'][0]} left {left} beside the output")
    gitignore = (repo / "data" / ".gitignore").read_text()
    assert all(p in gitignore.splitlines() for p in LEFTOVER_PATTERNS), gitignore
    assert _shown(repo) == []
    killed = tally.counts.pop("killed", 0)
    tally.counts.pop("finished", 0)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 20 and killed >= 15, killed


@pytest.mark.slow
def test_a_stage_dvc_restores_from_its_run_cache(big: dict[str, Path], tmp_path: Path) -> None:
    """import@scoop_rice killed while it replaces its store, then params set to those of an
    earlier run: DVC restores that run's output from its run-cache and runs nothing of this
    project; `git status` shows no leftover, and the next s2 process to open it removes them."""
    repo = make_dvc_repo(tmp_path / "repo", (REPO / "params.yaml").read_text())
    raw = repo / "data" / "raw" / "scoop_rice.hdf5"
    raw.parent.mkdir(parents=True)
    os.link(big["hdf5"], raw)
    stage, key = "import@scoop_rice", "sources.scoop_rice.storage"
    for images in ("jpegxl", "zstd"):  # two runs in the run-cache
        edit_params(repo, {key: {"images": images}})
        assert ran(dvc(repo, "repro", stage)) == {"check", stage}  # a params edit: checked
    edit_params(repo, {key: {"images": "lz4"}})
    out = repo / "data" / "imported" / "scoop_rice.zarr"
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "dvc", "repro", stage],
        cwd=repo,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not list(
        out.parent.glob(f".{out.name}.partial-*/data/*/c")
    ):
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert list(out.parent.glob(f".{out.name}.partial-*")), "the kill came too late"
    assert (out.parent / f".{out.name}.lock").exists()
    edit_params(repo, {key: {"images": "zstd"}})
    res = dvc(repo, "repro", stage)
    assert ran(res) == {"check"} and "skipping run" in res.stdout, res.stdout
    assert _shown(repo) == [], "git status shows the killed writer's leftovers"
    assert main(["inspect", str(out)]) == 0  # the next s2 process that opens it
    assert sorted(p.name for p in out.parent.iterdir()) == [".gitignore", out.name]
