"""The output rules: what may be written where, by one writer at a time, leaving nothing behind.

Every command that writes (the importers, the derived stages through `StoreWriter`, the sample
writers) claims its output here, so the rules live once:

- An output that is, contains or lies inside one of the command's inputs is refused, with or
  without `--force`: replacing it would destroy the input.
- Nothing there (or an empty folder): write. Anything else needs `--force`, and `--force`
  replaces only what this project wrote (a store whose root attributes say `s2-pipeline`, or
  what the sample writer's `owned` test recognises); anything else is refused with a message
  saying what is there. A symbolic link is replaced as a link: its target is never touched.
- One writer per output: a lock file beside it (`.<name>.lock`, an advisory `flock`, released
  by the kernel when its holder dies, even by kill -9) says who holds it (pid, host, since
  when, command); a second writer is refused with that. Holding the lock is what proves that
  partial folders of the output (`.<name>.partial-*`) belong to writers that are gone, so
  only then are they removed.
- The work goes into a partial sibling; `commit` re-checks the output, then swaps the partial
  in with one atomic rename (Linux `renameat2`: `RENAME_EXCHANGE` / `RENAME_NOREPLACE`; two
  renames elsewhere) and removes what was replaced, so no `.old-*` stays behind.
- A writer killed with kill -9 leaves its partial and its lock file; nothing of this project
  runs when DVC then restores the output from its run-cache. So, before the lock is taken, the
  output's folder ignores those names when it lies in a git work tree (`ignore_leftovers`: a
  `.gitignore` block, unless git already ignores them), and every later claim or reader of the
  output removes what a dead writer left (`sweep_leftovers`).
- An OSError while writing (a full disk) names the output, and the file inside it.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import ctypes.util
import datetime
import errno
import fcntl
import glob
import json
import logging
import os
import re
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO

from pipeline import interrupts
from pipeline.errors import StoreError, os_error_message

log = logging.getLogger(__name__)

PRODUCER = "s2-pipeline"
PARTIAL = ".partial-"
_ZARR_TMP = re.compile(r"zarr\.[0-9a-f]{32}\.partial$")  # zarr writes zarr.json through one
Owned = Callable[[Path], bool]  # "did this project write what is at this path?"


# ---------------------------------------------------------------------------------------------
# What is there


def is_store(path: Path) -> bool:
    """A zarr store this project wrote: zarr.json whose attributes name the producer."""
    try:
        meta = json.loads((path / "zarr.json").read_bytes())
        producer = meta["attributes"]["producer"]
        return isinstance(producer, dict) and producer.get("name") == PRODUCER
    except (OSError, ValueError, KeyError, TypeError):
        return False


def describe(path: Path) -> str:
    """What is at `path`, in a few words, for messages."""
    if path.is_symlink():
        target = os.readlink(path)
        return f"a symbolic link to {target}" + ("" if path.exists() else " (dangling)")
    if path.is_dir():
        try:
            names = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())
        except OSError as exc:
            return f"a folder that cannot be listed ({os_error_message(exc, path)})"
        if not names:
            return "an empty folder"
        if (path / "zarr.json").is_file():
            return "a zarr store not written by s2-pipeline (or with damaged attributes)"
        more = f" and {len(names) - 3} more" if len(names) > 3 else ""
        return f"a folder holding {', '.join(names[:3])}{more}"
    if path.is_file():
        return f"a file of {path.stat().st_size} bytes"
    return "something that is neither a file nor a folder"


def _empty_dir(path: Path) -> bool:
    try:
        return path.is_dir() and not path.is_symlink() and not any(path.iterdir())
    except OSError:
        return False


def _not_replaceable(path: Path, owned: Owned) -> str | None:
    """Why `--force` may not replace what is at `path` (None: it may)."""
    if not os.path.lexists(path) or _empty_dir(path):
        return None
    if path.is_symlink():
        if not path.exists() or owned(path):  # a dangling link or a link to ours: the link goes
            return None
        return f"it is {describe(path)}, which s2-pipeline did not write"
    if owned(path):
        return None
    return f"it is {describe(path)}, not something s2-pipeline wrote"


def _resolved(path: Path) -> Path:
    return Path(os.path.realpath(path))


def check_inputs(out: Path, inputs: Sequence[Path]) -> None:
    """Refuse an output that is, contains or lies inside an input (whatever --force says)."""
    target = _resolved(out.parent) / out.name
    link = _resolved(out) if out.is_symlink() else None
    for given in inputs:
        src = _resolved(Path(given))
        for where in filter(None, (target, link)):
            if where == src or (where.exists() and src.exists() and os.path.samefile(where, src)):
                raise StoreError(f"{out}: is the input {given}; write the output elsewhere")
            if src in where.parents:
                raise StoreError(
                    f"{out}: lies inside the input {given}; write the output elsewhere"
                )
            if where in src.parents:
                raise StoreError(
                    f"{out}: contains the input {given}, which replacing it would delete; "
                    "write the output elsewhere"
                )


def check_output(
    out: str | Path,
    *,
    inputs: Sequence[str | Path] = (),
    force: bool = False,
    owned: Owned = is_store,
    what: str = "store",
) -> None:
    """Every rule that can be checked without writing: inputs, existence, --force, the folder.
    `what` names what `owned` recognises: "store" (one written by s2-pipeline), or a whole
    phrase ("a picture or video file") where `owned` does not ask who wrote it.

    Importers call it before their (slow) checks of the input; `claim_output` calls it again
    under the lock, and `OutputClaim.commit` once more before the rename.
    """
    out = Path(out)
    check_inputs(out, [Path(p) for p in inputs])
    if os.path.lexists(out) and not _empty_dir(out):
        if not force:
            raise StoreError(f"{out}: already exists; pass --force to replace it")
        why = _not_replaceable(out, owned)
        if why:
            if what.startswith(("a ", "an ")):  # a whole phrase: not "written by s2-pipeline"
                why, only = f"it is {describe(out)}", what
            else:
                only = f"a {what} written by s2-pipeline"
            raise StoreError(
                f"{out}: --force replaces only {only}, and {why}; "
                "remove it yourself or choose another output"
            )
    parent = out.parent
    if not parent.is_dir():
        what_is = "does not exist" if not os.path.lexists(parent) else "is not a folder"
        raise StoreError(f"{parent}: the output folder {what_is}; create it first")


# ---------------------------------------------------------------------------------------------
# One writer per output


def lock_path(out: Path) -> Path:
    return out.parent / f".{out.name}.lock"


def _holder(text: str) -> str:
    try:
        info = json.loads(text)
        return (
            f"pid {info['pid']} on host {info['host']}, since {info['since']}"
            f" ({info.get('command', '?')})"
        )
    except (ValueError, KeyError, TypeError):
        return "a process that has not said who it is yet"


def _same_file(path: Path, f: IO[str]) -> bool:
    """Is the open file `f` still the one at `path` (not removed or replaced meanwhile)?"""
    try:
        st, held = os.stat(path), os.fstat(f.fileno())
    except OSError:
        return False
    return (st.st_dev, st.st_ino) == (held.st_dev, held.st_ino)


def _dead_writer(note: str) -> bool:
    """Does the lock note name a process of this host that is gone? (Its lock, then, is held
    for a moment by a sweep removing what it left, `sweep_leftovers`.)"""
    try:
        info = json.loads(note)
        if info["host"] != socket.gethostname():
            return False
        os.kill(int(info["pid"]), 0)
    except ProcessLookupError:
        return True
    except (ValueError, KeyError, TypeError, OSError, OverflowError):
        return False
    return False


class OutputLock:
    """An exclusive advisory lock on one output, held while its writer runs."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = lock_path(out)
        self.file: IO[str] | None = None

    def acquire(self) -> None:
        waits = 0
        while True:
            try:
                f = open(self.path, "a+")  # noqa: SIM115 - held open as the lock itself
            except OSError as exc:
                raise StoreError(
                    f"{self.out}: cannot create its lock file ({os_error_message(exc, self.path)})"
                ) from None
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                f.seek(0)
                note = f.read()
                holder = _holder(note)
                gone = not _same_file(self.path, f)  # its holder (a sweep) just removed it
                f.close()
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    raise StoreError(
                        f"{self.out}: cannot lock it ({os_error_message(exc, self.path)})"
                    ) from None
                if gone:
                    continue
                if _dead_writer(note) and waits < 50:  # a sweep holds it for a moment
                    waits += 1
                    time.sleep(0.01)
                    continue
                raise StoreError(
                    f"{self.out}: another s2 process is writing it ({holder}); wait for it to "
                    f"finish, or stop it (if that process is gone, remove {self.path})"
                ) from None
            # The previous holder may have removed the file between our open and our lock.
            if _same_file(self.path, f):
                break
            f.close()
        self.file = f
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:200],
        }
        with contextlib.suppress(OSError):  # a full disk: the lock holds without the note
            f.seek(0)
            f.truncate()
            f.write(json.dumps(info))
            f.flush()

    def release(self) -> None:
        if self.file is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)  # while still locked, so no one locks a file about to go
        # A note that could not be written (a full disk) is still buffered: closing flushes it
        # and fails again, which must not replace the error that names the output.
        with contextlib.suppress(OSError):
            self.file.close()
        self.file = None


# ---------------------------------------------------------------------------------------------
# What killed writers leave: ignored by git, removed by whoever comes next

LEFTOVER_PATTERNS = (f".*{PARTIAL}*", ".*.lock", ".*.old-*")  # the names beside an output
_IGNORE_NOTE = "# s2-pipeline: partial outputs and locks of running (or killed) writers"


_LEFTOVER = re.compile(r"^\.(?P<name>.+)\.(?:partial-.+|old-.+|lock)$")


def _leftovers(out: Path) -> list[Path]:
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
    stale = _leftovers(out)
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
        if not _same_file(lock, f) or not _our_note(f):
            return  # a new writer's lock took its place meanwhile, or someone else's file
        stale = _leftovers(out)  # under the lock: every one of them is a dead writer's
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

    folder = _resolved(folder)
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


def _hdf5_errno(exc: BaseException) -> int | None:
    """The errno in an HDF5 library error (h5py raises a RuntimeError when a write fails at
    close: `... file write failed: ..., errno = 28, error message = 'No space left ...'`)."""
    found = re.search(r"\berrno = (\d+)", str(exc))
    return int(found[1]) if found and int(found[1]) else None


def writing_failed(out: Path, exc: OSError, tmp: Path | None = None) -> StoreError:
    """An OSError while writing `out` (into its partial `tmp`), naming `out` and the file in
    it, never the hidden partial's own name: `x.zarr: writing data/a/zarr.json failed: ...`."""
    names = [n for n in (exc.filename, exc.filename2) if n is not None]
    inside = []
    for name in names:
        p = Path(os.fsdecode(name))
        if tmp is not None and (p == tmp or tmp in p.parents):
            rel = p.relative_to(tmp).as_posix()
            inside.append(_ZARR_TMP.sub("zarr.json", rel) if rel != "." else "")
    at = next((f" {r}" for r in inside if r), "")
    plain = OSError(exc.errno, exc.strerror) if inside or not names else exc
    return StoreError(f"{out}: writing{at} failed: {os_error_message(plain)}")


# ---------------------------------------------------------------------------------------------
# Renames


def _renameat2() -> Callable[[Path, Path, int], None] | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError, TypeError):
        return None
    at_fdcwd = -100

    def call(src: Path, dst: Path, flags: int) -> None:
        if fn(at_fdcwd, os.fsencode(src), at_fdcwd, os.fsencode(dst), flags) != 0:
            code = ctypes.get_errno()
            raise OSError(code, os.strerror(code), str(dst))

    return call


_RENAMEAT2 = _renameat2() if sys.platform.startswith("linux") else None
RENAME_NOREPLACE, RENAME_EXCHANGE = 1, 2
_UNSUPPORTED = (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP)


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


def _place(tmp: Path, out: Path) -> Path | None:
    """Put `tmp` at `out` atomically; return where the replaced thing now is (None: nothing)."""
    if _RENAMEAT2 is not None:
        try:
            if os.path.lexists(out):
                _RENAMEAT2(tmp, out, RENAME_EXCHANGE)
                return tmp  # the old output now sits at the partial's name
            _RENAMEAT2(tmp, out, RENAME_NOREPLACE)
            return None
        except OSError as exc:
            if exc.errno == errno.EEXIST:
                raise StoreError(
                    f"{out}: appeared while the output was being written; not replacing it"
                ) from None
            if exc.errno not in _UNSUPPORTED:
                raise
    old = None
    if os.path.lexists(out):
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(out, old)
    os.rename(tmp, out)
    return old


def _swap_back(old: Path, out: Path, tmp: Path) -> None:
    """Undo `_place`: what was at `out` goes back there, the new output back to `tmp`."""
    if old == tmp and _RENAMEAT2 is not None:
        _RENAMEAT2(tmp, out, RENAME_EXCHANGE)
        return
    os.rename(out, tmp)
    os.rename(old, out)


_SWEEP: set[Path] = set()


def _sweep() -> None:
    for path in _SWEEP:
        if os.path.lexists(path):
            remove(path)


def _sweep_at_exit(path: Path) -> None:
    """Remove `path` again when the process ends. zarr writes a store's metadata files from a
    thread pool; when one write fails (a full disk) the others may still land after the
    partial folder was removed. Python joins those threads before it runs atexit handlers."""
    if not _SWEEP:
        atexit.register(_sweep)
    _SWEEP.add(path)


# ---------------------------------------------------------------------------------------------
# The claim


class OutputClaim:
    """An output being written: checked, locked, with a partial sibling to write into.

    Use as a context manager: on the way out, without `commit`, the partial is removed (on an
    error, Ctrl-C, SIGTERM, SIGHUP) and the lock released. `commit` puts the partial in place.
    """

    def __init__(
        self,
        out: str | Path,
        *,
        inputs: Sequence[str | Path] = (),
        force: bool = False,
        owned: Owned = is_store,
        what: str = "store",
        suffix: str = "",
    ) -> None:
        self.out = Path(out)
        self.inputs = [Path(p) for p in inputs]
        self.force, self.owned, self.what = force, owned, what
        check_output(self.out, inputs=self.inputs, force=force, owned=owned, what=what)
        ignore_leftovers(self.out.parent)  # before the lock file and the partial exist
        sweep_folder(self.out.parent)  # what killed writers left here
        self.lock = OutputLock(self.out)
        try:
            # Signals wait while the lock is taken, so a lock file is never left half-made.
            with interrupts.deferred():
                self.lock.acquire()
                # Checked again under the lock: the first check may have raced another writer.
                check_output(self.out, inputs=self.inputs, force=force, owned=owned, what=what)
                self._remove_stale()
        except BaseException:
            self.lock.release()
            raise
        # `suffix`: a picture's extension, by which its writer picks the format.
        name = f".{self.out.name}{PARTIAL}{uuid.uuid4().hex[:8]}{suffix}"
        self.tmp = self.out.parent / name
        self.committed = False

    def _remove_stale(self) -> None:
        """Partial and replaced outputs left by killed writers: ours to remove, as we hold the
        lock, so their writers are gone."""
        for stale in _leftovers(self.out):
            log.info("removing %s, left by a writer that was killed", stale)
            remove(stale)

    def commit(self) -> Path:
        """Re-check the output and put the partial in its place, atomically."""
        interrupts.check()
        check_output(
            self.out, inputs=self.inputs, force=self.force, owned=self.owned, what=self.what
        )
        with interrupts.deferred():
            old = _place(self.tmp, self.out)
            if old is not None and _not_replaceable(old, self.owned):
                # Something else took the output's place after the check: give it back.
                _swap_back(old, self.out, self.tmp)
                raise StoreError(
                    f"{self.out}: was replaced by {describe(self.out)} while the output was "
                    "being written; not replacing it"
                )
            self.committed = True
            if old is not None:
                remove(old)
        return self.out

    def abort(self) -> None:
        if not self.committed:
            remove(self.tmp)
            _sweep_at_exit(self.tmp)

    def close(self) -> None:
        self.abort()
        self.lock.release()

    def __enter__(self) -> OutputClaim:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
        if isinstance(exc, OSError):  # a full disk, say: name the output, not the partial
            raise writing_failed(self.out, exc, self.tmp) from exc
        if isinstance(exc, RuntimeError) and (code := _hdf5_errno(exc)):
            raise writing_failed(self.out, OSError(code, os.strerror(code)), self.tmp) from exc


def claim_output(
    out: str | Path,
    *,
    inputs: Sequence[str | Path] = (),
    force: bool = False,
    owned: Owned = is_store,
    what: str = "store",
    suffix: str = "",
) -> OutputClaim:
    """Check and lock `out` for writing; see `OutputClaim`."""
    return OutputClaim(out, inputs=inputs, force=force, owned=owned, what=what, suffix=suffix)


_PICTURE_MAGIC = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"GIF8", b"BM", b"II*\x00", b"MM\x00*")


PICTURE = "a picture or video file (PNG, JPEG, MP4, ...)"  # what `is_picture` recognises


def is_picture(path: Path) -> bool:
    """A picture or a video file (PNG, JPEG, GIF, BMP, TIFF, WebP, MP4 / QuickTime), by its
    first bytes: what `--force` may replace where `s2 features` or `s2 preview` writes; a
    folder, a text file, a store are never replaced."""
    try:
        if not path.is_file():
            return False
        with path.open("rb") as f:
            head = f.read(12)
    except OSError:
        return False
    webp = head[:4] == b"RIFF" and head[8:12] == b"WEBP"
    return head.startswith(_PICTURE_MAGIC) or webp or head[4:8] == b"ftyp"
