"""What killed writers leave beside an output, ignored by git and removed by whoever comes next.

A writer killed with kill -9 leaves its partial (`.<name>.partial-*`) and its lock file, and
nothing of this project runs when DVC then restores the output from its run-cache. So the
output's folder ignores those names in a git work tree (`ignore_leftovers`), and every later
claim or reader of the output removes them once no live process holds the lock
(`sweep_leftovers`).
"""

from __future__ import annotations

import contextlib
import fcntl
import glob
import json
import logging
import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import IO

from pipeline.errors import os_error_message
from pipeline.store.locks import lock_path, same_file

log = logging.getLogger(__name__)

PARTIAL = ".partial-"  # a writer's work goes into `.<name>.partial-<id>` beside the output
LEFTOVER_PATTERNS = (f".*{PARTIAL}*", ".*.lock", ".*.old-*")  # the names beside an output
_IGNORE_NOTE = "# s2-pipeline: partial outputs and locks of running (or killed) writers"


_LEFTOVER = re.compile(r"^\.(?P<name>.+)\.(?:partial-.+|old-.+|lock)$")


def leftovers_of(out: Path) -> list[Path]:
    """Partial and replaced copies of `out` beside it (`.<name>.partial-*`, `.<name>.old-*`)."""
    try:
        found = [
            p
            for pattern in (PARTIAL, ".old-")
            for p in out.parent.glob(f".{glob.escape(out.name)}{pattern}*")
        ]
    except OSError:
        return []
    return sorted(p for p in found if (m := _LEFTOVER.match(p.name)) and m["name"] == out.name)


def _our_note(f: IO[str]) -> bool:
    """Is the lock file `f` one of ours: empty (killed before its note) or our JSON note?"""
    try:
        text = f.read(4096)
        info = json.loads(text) if text.strip() else {"pid": None, "host": None}
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and {"pid", "host"} <= info.keys()


def sweep_leftovers(out: str | Path) -> None:
    """Remove what a killed writer of `out` left beside it: its partial copies and its lock
    file, when no live process holds that lock (the kernel releases a dead holder's `flock`).
    Readers and claims call it, so the first s2 process to open the folder after a kill cleans
    it, including after DVC restored the output from its run-cache without running anything.
    A live writer's lock is never taken, so a running writer is never disturbed; a lock file
    that is not one of ours is left alone."""
    out = Path(out)
    lock = lock_path(out)
    stale = leftovers_of(out)
    if not os.path.lexists(lock):
        # A writer holds its lock file for its partial's whole life: without one, they are stale.
        for path in stale:
            log.info("removing %s, left by a writer that was killed", path)
            remove(path)
        return
    try:
        f = open(lock)  # noqa: SIM115 - closed below
    except OSError:
        return
    try:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return  # held: its writer is alive
        if not same_file(lock, f) or not _our_note(f):
            return  # a new writer's lock took its place meanwhile, or someone else's file
        stale = leftovers_of(out)  # under the lock: every one of them is a dead writer's
        with contextlib.suppress(OSError):
            os.unlink(lock)  # while locked, as `OutputLock.release` does
    finally:
        f.close()
    log.info("removing %s, left by a writer that was killed", lock)
    for path in stale:
        log.info("removing %s, left by a writer that was killed", path)
        remove(path)


def sweep_folder(folder: str | Path) -> None:
    """`sweep_leftovers` for every output of `folder` that has leftovers beside it (one
    listing of the folder): a store's reader cleans its neighbours too, such as the partial
    of a first run killed before its output ever existed."""
    folder = Path(folder)
    try:
        names = os.listdir(folder)
    except OSError:
        return
    for name in sorted({m["name"] for n in names if (m := _LEFTOVER.match(n))}):
        sweep_leftovers(folder / name)


def _git_work_tree(folder: Path) -> bool:
    return any(os.path.lexists(p / ".git") for p in (folder, *folder.parents))


def ignore_leftovers(folder: Path) -> None:
    """Make git ignore the leftover names (`LEFTOVER_PATTERNS`) in `folder`, when it lies in a
    git work tree and git does not ignore them yet: a block appended to `folder/.gitignore`
    (created if need be, beside the output names DVC writes there). A lock file or partial of a
    killed writer then never shows in `git status`. Best effort: a failure only logs."""
    import subprocess

    folder = resolved(folder)
    if not _git_work_tree(folder):
        return
    probes = [".s2-probe.partial-0", ".s2-probe.lock", ".s2-probe.old-0"]
    try:
        run = subprocess.run(
            ["git", "check-ignore", "--", *probes],
            cwd=folder,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return
    if run.returncode not in (0, 1) or len(run.stdout.split()) == len(probes):
        return  # not a work tree after all (128), or every name is ignored already
    path = folder / ".gitignore"
    try:
        text = path.read_text() if path.exists() else ""
        block = "\n".join([_IGNORE_NOTE, *LEFTOVER_PATTERNS]) + "\n"
        if _IGNORE_NOTE in text:
            return
        tmp = folder / f".gitignore.s2-{uuid.uuid4().hex[:8]}"
        tmp.write_text(text + ("\n" if text and not text.endswith("\n") else "") + block)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        log.warning("could not write %s: %s", path, os_error_message(exc, path))


def resolved(path: Path) -> Path:
    return Path(os.path.realpath(path))


def remove(path: Path) -> None:
    """Remove a file, a link (never its target) or a folder; say so if it cannot be done.

    A folder is tried a few times: a writer's I/O threads (zarr's) may still be finishing a
    file in it when an error makes the writer give up."""
    for attempt in range(10):
        try:
            if path.is_symlink() or not path.is_dir():
                path.unlink(missing_ok=True)
            else:
                shutil.rmtree(path)
        except OSError as exc:
            if attempt == 9:
                log.warning("could not remove %s: %s", path, os_error_message(exc, path))
        if not os.path.lexists(path):
            return
        time.sleep(0.02)
