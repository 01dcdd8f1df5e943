"""A real git + DVC repository in a temporary folder, holding the project's stage graph.

The one helper for tests that run `dvc`: it copies dvc.yaml and every folder of code a stage
lists as a dep (a stage whose dep is missing does not run), writes the test's params.yaml and
runs `git init` + `dvc init`. `dvc(repo, ...)` runs DVC from the test's interpreter, with its
folder first on PATH so the stages' `python` is the same one; `ran` says which stages a run
ran, `lock_md5` what they wrote, `edit_params` edits params.yaml as a user's editor would.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

import yaml

from tests.conftest import REPO

# The folders dvc.yaml's code deps live in (scripts/stage_deps.py writes them).
CODE = ("stages", "pipeline", "trainer", "s2-zarr-codecs")
TIMEOUT = 900  # seconds a command may run (a busy 2-core machine runs it several times slower)


def run(
    repo: Path, *args: str, env: Mapping[str, str] | None = None, check: bool = True
) -> subprocess.CompletedProcess[str]:
    """Run a command in `repo`; `check` fails the test with its output on a non-zero exit."""
    full = dict(os.environ)
    full["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{full.get('PATH', '')}"
    full.update(env or {})
    # Its own session, so that a run past the time limit is stopped with everything it started
    # (a stage script left running holds its output's lock and fails the tests after it).
    proc = subprocess.Popen(
        list(args),
        cwd=repo,
        env=full,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise AssertionError(f"{' '.join(args)} ran past {TIMEOUT} s; stopped it") from None
    res = subprocess.CompletedProcess(list(args), proc.returncode, out, err)
    if check and res.returncode != 0:
        raise AssertionError(f"{' '.join(args)} failed:\n{res.stdout}\n{res.stderr}")
    return res


def dvc(
    repo: Path, *args: str, env: Mapping[str, str] | None = None, check: bool = True
) -> subprocess.CompletedProcess[str]:
    return run(repo, sys.executable, "-m", "dvc", *args, env=env, check=check)


def make_dvc_repo(root: Path, params: str) -> Path:
    """`root` as a fresh git + DVC repository with the project's dvc.yaml, code and `params`."""
    root.mkdir(parents=True, exist_ok=True)
    shutil.copy(REPO / "dvc.yaml", root / "dvc.yaml")
    for name in CODE:
        shutil.copytree(REPO / name, root / name, ignore=shutil.ignore_patterns("__pycache__"))
    (root / "params.yaml").write_text(params)
    run(root, "git", "init", "-q")
    run(root, "git", "config", "user.email", "t@example.com")
    run(root, "git", "config", "user.name", "t")
    dvc(root, "init", "-q")
    dvc(root, "config", "core.analytics", "false")
    return root


def ran(res: subprocess.CompletedProcess[str]) -> set[str]:
    """The stages a `dvc repro` or `dvc exp run` ran."""
    return set(re.findall(r"Running stage '([^']+)'", res.stdout))


def lock_md5(repo: Path) -> dict[str, str]:
    """Every stage output's md5 as DVC recorded it: equal md5, equal bytes."""
    lock = yaml.safe_load((repo / "dvc.lock").read_text())
    return {o["path"]: o["md5"] for st in lock["stages"].values() for o in st.get("outs", [])}


def edit_params(repo: Path, change: dict[str, object]) -> None:
    """Set dotted keys in params.yaml as a user's editor would: comments and order kept."""
    from ruamel.yaml import YAML

    y = YAML()
    data = y.load((repo / "params.yaml").read_text())
    for dotted, value in change.items():
        *path, last = dotted.split(".")
        node = data
        for k in path:
            node = node.setdefault(k, {})
        node[last] = value
    with (repo / "params.yaml").open("w") as f:
        y.dump(data, f)
