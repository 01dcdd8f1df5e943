"""sha256 of source files for provenance: hashed in a child process during an import, cached.

Both importers record the content hash of what they read (HDF5: the file's own sha256, which
`sha256sum` reproduces; bags: `combined_sha256` of their files' digests), and hashing costs about
as much as reading the input, so it runs alongside the import, in a child process: a thread
would mostly wait for the GIL behind the import loop, a process runs on another core. Digests
are cached by (size, mtime, ctime, inode), as DVC caches its own, so re-importing the same
files with other params does not hash them again. One module, so the importers share one
mechanism and one cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import SourceError
from pipeline.store.digests import user_cache_dir

_HASH_CHILD = """
import hashlib, os, signal, sys, threading, time
# The parent decides when to stop: Ctrl-C reaches the whole process group, and a child that
# died of it first would turn the parent's clean interrupt into a hashing error.
signal.signal(signal.SIGINT, signal.SIG_IGN)
parent = int(sys.argv[1])

def watch():  # the child dies with its parent, however the parent died (kill -9 included)
    while os.getppid() == parent:
        time.sleep(0.2)
    os._exit(1)

threading.Thread(target=watch, daemon=True).start()
buf = memoryview(bytearray(1 << 20))
for name in sys.stdin.buffer.read().split(b"\\0"):
    digest = hashlib.sha256()
    with open(name, "rb") as f:
        while n := f.readinto(buf):
            digest.update(buf[:n])
    print(digest.hexdigest(), flush=True)
"""


def combined_sha256(digests: Sequence[str]) -> str:
    """One digest for many files: sha256 over their sha256 hex digests, in path order."""
    return hashlib.sha256("".join(digests).encode()).hexdigest()


class BackgroundDigests:
    """sha256 of every file, computed by a child process while the import runs.

    Files whose digest is cached are not hashed again. `what` names the files in the error
    raised when one cannot be read. `close` ends the child if `digests` was not called (the
    import failed): call it in a `finally`, or open with `contextlib.closing`.
    """

    def __init__(self, files: Sequence[Path], what: str) -> None:
        self.files = sorted({f.resolve() for f in files})
        self.what = what
        self.cache = DigestCache()
        self.known = {f: d for f in self.files if (d := self.cache.get(f))}
        self.todo = [f for f in self.files if f not in self.known]
        self.proc: subprocess.Popen[bytes] | None = None
        if self.todo:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", _HASH_CHILD, str(os.getpid())],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
            )
            assert self.proc.stdin is not None
            self.proc.stdin.write(b"\0".join(os.fsencode(f) for f in self.todo))
            self.proc.stdin.close()

    def digests(self) -> dict[Path, str]:
        """Every file's sha256 hex digest, by resolved path (waits for the child)."""
        if self.proc is not None:
            assert self.proc.stdout is not None and self.proc.stderr is not None
            out, err = self.proc.stdout.read(), self.proc.stderr.read()
            if self.proc.wait():
                last = (err.decode(errors="replace").strip().splitlines() or ["killed"])[-1]
                raise SourceError(f"cannot read {self.what} to hash it: {last}")
            computed = dict(zip(self.todo, out.decode().split(), strict=True))
            self.cache.put(computed)
            self.known.update(computed)
            self.proc = None
        return self.known

    def close(self) -> None:
        """End the child if it still runs (the import failed)."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            for pipe in (self.proc.stdout, self.proc.stderr):
                if pipe is not None:
                    pipe.close()


class DigestCache:
    """File digests keyed by path and (size, mtime, ctime, inode); a miss on any change.

    Lives in $S2_CACHE_DIR, else $XDG_CACHE_HOME/s2-pipeline or ~/.cache/s2-pipeline; a
    cache that cannot be read or written is simply not used.
    """

    MAX_ENTRIES = 20_000

    def __init__(self) -> None:
        self.path = user_cache_dir() / "file-sha256.json"
        self.entries = self._load()

    def _load(self) -> dict[str, list[Any]]:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    @staticmethod
    def _key(path: Path) -> list[int]:
        st = path.stat()
        return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]

    def get(self, path: Path) -> str | None:
        entry = self.entries.get(str(path))
        with contextlib.suppress(OSError):
            if entry and entry[:4] == self._key(path):
                return str(entry[4])
        return None

    def put(self, digests: dict[Path, str]) -> None:
        with contextlib.suppress(OSError):
            fresh = {str(p): [*self._key(p), d] for p, d in digests.items()}
            self.entries.update(fresh)
            keep = list({**self._load(), **fresh}.items())[-self.MAX_ENTRIES :]
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
            tmp.write_text(json.dumps(dict(keep)))
            os.replace(tmp, self.path)  # atomic: concurrent imports never see half a file
