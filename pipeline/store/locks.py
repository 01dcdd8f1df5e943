"""One writer per output: an advisory lock file beside it that says who holds it.

`.<name>.lock` is held with `flock` for the writer's whole life, so the kernel releases it when
the writer dies (kill -9 included); its note (pid, host, since, command) names the holder in the
refusal a second writer gets. Holding it is what proves that the output's partial folders are a
dead writer's (`pipeline.store.leftovers`).
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import IO

from pipeline.errors import StoreError, os_error_message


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


def same_file(path: Path, f: IO[str]) -> bool:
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
                gone = not same_file(self.path, f)  # its holder (a sweep) just removed it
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
            if same_file(self.path, f):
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
