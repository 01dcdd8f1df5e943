"""The output rules: what may be written where, by one writer at a time, leaving nothing behind.

Every command that writes (the importers, the derived stages through `StoreWriter`, the sample
writers) claims its output here, so the rules live once:

- An output that is, contains or lies inside one of the command's inputs is refused, with or
  without `--force`: replacing it would destroy the input.
- Nothing there (or an empty folder): write. Anything else needs `--force`, and `--force`
  replaces only what this project wrote (a store whose root attributes say `s2-pipeline`, or
  what the sample writer's `owned` test recognises); anything else is refused with a message
  saying what is there. A symbolic link is replaced as a link: its target is never touched.
- One writer per output (`pipeline.store.locks`): a lock file beside it (`.<name>.lock`, an
  advisory `flock`, released by the kernel when its holder dies, even by kill -9) says who
  holds it (pid, host, since when, command); a second writer is refused with that. Holding the
  lock is what proves that partial folders of the output (`.<name>.partial-*`) belong to
  writers that are gone, so only then are they removed.
- The work goes into a partial sibling; `commit` re-checks the output, then swaps the partial
  in with one atomic rename (Linux `renameat2`: `RENAME_EXCHANGE` / `RENAME_NOREPLACE`; two
  renames elsewhere) and removes what was replaced, so no `.old-*` stays behind.
- A writer killed with kill -9 leaves its partial and its lock file; nothing of this project
  runs when DVC then restores the output from its run-cache. So, before the lock is taken, the
  output's folder ignores those names when it lies in a git work tree (`ignore_leftovers`: a
  `.gitignore` block, unless git already ignores them), and every later claim or reader of the
  output removes what a dead writer left (`pipeline.store.leftovers`).
- An OSError while writing (a full disk) names the output, and the file inside it.
"""

from __future__ import annotations

import atexit
import ctypes
import ctypes.util
import errno
import json
import logging
import os
import re
import sys
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType

from pipeline import interrupts
from pipeline.errors import StoreError, os_error_message
from pipeline.store.leftovers import (
    PARTIAL,
    ignore_leftovers,
    leftovers_of,
    remove,
    resolved,
    sweep_folder,
)
from pipeline.store.locks import OutputLock

log = logging.getLogger(__name__)

PRODUCER = "s2-pipeline"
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


def check_inputs(out: Path, inputs: Sequence[Path]) -> None:
    """Refuse an output that is, contains or lies inside an input (whatever --force says)."""
    target = resolved(out.parent) / out.name
    link = resolved(out) if out.is_symlink() else None
    for given in inputs:
        src = resolved(Path(given))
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
        for stale in leftovers_of(self.out):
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


RECORDING = "a Rerun recording (.rrd)"  # what `is_recording` recognises


def is_recording(path: Path) -> bool:
    """A Rerun recording by its first bytes (`RRF2`, or `RRF0` of older SDKs): what `--force`
    may replace where `s2 view --save` writes."""
    try:
        if not path.is_file():
            return False
        with path.open("rb") as f:
            return f.read(4) in (b"RRF2", b"RRF0", b"RRIS")
    except OSError:
        return False
