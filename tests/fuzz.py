"""The harness of the hostile-input tests: damaged variants, a pool of warm workers, verdicts.

Every variant runs as a real `s2` command in a worker process (tests/fuzz_worker.py) with a
time limit, so a hang or a crash in a C library is caught and counted rather than taking the
test run down. A run's verdict is one of:

- `refused`: exit status 2 and exactly one `s2: error:` line, the last on stderr (log lines
  before it are allowed), no traceback, and nothing left at or beside the output;
- `imported`: exit status 0, and the caller then checks the output against a reference;
- `traceback`, `hang`, `bad exit` or `leftovers`: failures.

Totals are kept per family and printed at the end of the test run (conftest.py).
"""

from __future__ import annotations

import json
import os
import queue
import re
import subprocess
import sys
import threading
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tests.fuzz_worker import RESULT_MARK

REPO = Path(__file__).resolve().parents[1]
TOTALS: dict[str, Counter[str]] = {}
FAILURES: list[str] = []
SHOW = bool(os.environ.get("S2_FUZZ_SHOW"))
JOB_TIMEOUT = 60.0  # seconds: a tiny input imports in well under one
# A command that does real work (a Ray stage on tiny models: start a session and an actor,
# load the models) took 10 s on 2 quiet cores and 270 s at a load of 12 (the suite beside two
# busy processes): only past this bound is it a hang.
WORK_TIMEOUT = 600.0
# One tqdm progress bar, as drawn on stderr: "desc:  40%|####  | 6/15 [00:00<00:00, ...]".
PROGRESS = re.compile(r"[^\r\n]*?: +(\d+%\|[^|]*\| *)?[\d.]+\w?(/[\d.?]+\w?)?(\w+)? \[[^\]]*\] *")


# ---------------------------------------------------------------------------------------------
# Damage


def cut(data: bytes, rng: np.random.Generator) -> bytes:
    return data[: int(rng.integers(0, len(data)))]


def flip(data: bytes, rng: np.random.Generator, n: int | None = None) -> bytes:
    out = bytearray(data)
    for _ in range(n or int(rng.integers(1, 5))):
        i = int(rng.integers(0, len(out)))
        out[i] ^= int(rng.integers(1, 256))
    return bytes(out)


def damaged_copies(
    src: Path, dest: Path, rng: np.random.Generator, cuts: int, flips: int
) -> Iterator[tuple[str, Path]]:
    """Copies of the file `src` cut short or with bytes flipped, written under `dest`."""
    data = src.read_bytes()
    for i in range(cuts + flips):
        mutated = cut(data, rng) if i < cuts else flip(data, rng)
        name = f"{'cut' if i < cuts else 'flip'}{i:03d}"
        path = dest / name / src.name
        path.parent.mkdir(parents=True)
        path.write_bytes(mutated)
        yield name, path


# ---------------------------------------------------------------------------------------------
# Workers


class _Worker:
    def __init__(self, env: dict[str, str], log: Path, prefix: Sequence[str] = ()) -> None:
        self.log = log.open("ab")
        self.proc = subprocess.Popen(
            [*prefix, sys.executable, "-m", "tests.fuzz_worker"],
            cwd=REPO,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        first = self._next(120.0)
        if first is None or not first.get("ready"):
            raise RuntimeError(f"fuzz worker did not start (see {log})")

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith(RESULT_MARK):
                self.lines.put(line[len(RESULT_MARK) :])
        self.lines.put(None)

    def _next(self, timeout: float) -> dict[str, Any] | None:
        try:
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            return None
        return None if line is None else dict(json.loads(line))

    def run(self, job: dict[str, Any], timeout: float) -> dict[str, Any] | None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()
        return self._next(timeout)

    def stop(self) -> None:
        self.proc.kill()
        self.proc.wait()
        self.log.close()


class Pool:
    """Warm workers running jobs in parallel; a job past its time limit is a hang. `prefix`
    runs each worker under a command (`unshare -rm`: a private mount namespace)."""

    def __init__(
        self, n: int, env: dict[str, str], log_dir: Path, prefix: Sequence[str] = ()
    ) -> None:
        self.env, self.log_dir, self.prefix = env, log_dir, list(prefix)
        self.workers = [self._spawn(i) for i in range(n)]

    def _spawn(self, i: int) -> _Worker:
        return _Worker(self.env, self.log_dir / f"worker{i}.log", self.prefix)

    def map(self, jobs: Sequence[dict[str, Any]], timeout: float = JOB_TIMEOUT) -> list[Any]:
        results: list[Any] = [None] * len(jobs)
        todo: queue.Queue[int] = queue.Queue()
        for i in range(len(jobs)):
            todo.put(i)

        def drive(slot: int) -> None:
            while True:
                try:
                    i = todo.get_nowait()
                except queue.Empty:
                    return
                result = self.workers[slot].run(jobs[i], timeout)
                if result is None:  # hung or died: replace the worker
                    self.workers[slot].stop()
                    self.workers[slot] = self._spawn(slot)
                    result = {"hang": True}
                results[i] = result

        threads = [threading.Thread(target=drive, args=(s,)) for s in range(len(self.workers))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return results

    def close(self) -> None:
        for w in self.workers:
            w.stop()


# ---------------------------------------------------------------------------------------------
# Verdicts


def cli_job(*argv: str | Path) -> dict[str, Any]:
    return {"kind": "cli", "argv": [str(a) for a in argv]}


def call_job(fn: str, *args: Any) -> dict[str, Any]:
    return {"kind": "call", "fn": fn, "args": [str(a) if isinstance(a, Path) else a for a in args]}


def leftovers(out: Path, imported: bool) -> list[str]:
    """Anything beside the output that a run left (partial stores, locks, replaced stores),
    and the output itself after a refusal."""
    found = [p.name for p in out.parent.glob(f".{out.name}.*")]
    if not imported and os.path.lexists(out):
        found.append(out.name)
    return found


def verdict(result: dict[str, Any], out: Path | None) -> str:
    if result.get("hang"):
        return "hang"
    err = result["stderr"]
    if result.get("traceback") or "Traceback (most recent call last)" in err:
        return "traceback"
    # Progress bars (tqdm, on stderr as in a terminal) are not messages.
    lines = [text for line in err.splitlines() if (text := PROGRESS.sub("", line).strip("\r "))]
    errors = [line for line in lines if line.startswith("s2: error: ")]
    noise = [line for line in lines if not line.startswith(("s2: error: ", "WARNING: ", "INFO: "))]
    raw_errno = any("[Errno" in line for line in errors)  # say what happened, not its number
    if result["rc"] == 2 and len(errors) == 1 and lines[-1] == errors[0] and not noise:
        if raw_errno:
            return "bad exit"
        kind = "refused"
    elif result["rc"] == 0 and not errors and not noise:
        kind = "imported"
    else:
        return "bad exit"
    if out is not None and leftovers(out, kind == "imported"):
        return "leftovers"
    return kind


@dataclass
class Tally:
    """The verdicts of one family of variants; recorded into the run's totals."""

    family: str
    counts: Counter[str] = field(default_factory=Counter)
    failures: list[str] = field(default_factory=list)

    def add(self, name: str, kind: str, result: dict[str, Any] | None = None) -> None:
        if SHOW and result:  # S2_FUZZ_SHOW=1: every verdict with its last line, to read them
            last = (result.get("stderr") or "").strip().splitlines()[-1:] or [""]
            print(f"{self.family}/{name}: {kind}: {last[0][:400]}", file=sys.stderr)
        self.counts["inputs tried"] += 1
        label = {"refused": "clean refusals", "imported": "exact imports"}.get(kind, kind)
        self.counts[label] += 1
        if kind not in ("refused", "imported"):
            detail = ""
            if result:
                detail = (result.get("traceback") or result.get("stderr") or "")[-600:]
            self.failures.append(f"{self.family}/{name}: {kind}: {detail}")

    def not_exact(self, name: str, why: str) -> None:
        """An import that succeeded but differs from the reference."""
        self.counts["exact imports"] -= 1
        self.counts["wrong imports"] += 1
        self.failures.append(f"{self.family}/{name}: imported, but {why}")

    def record(self) -> None:
        total = TOTALS.setdefault(self.family, Counter())
        total.update(self.counts)
        FAILURES.extend(self.failures)


def summary_lines() -> list[str]:
    keys = [
        "inputs tried",
        "clean refusals",
        "exact imports",
        "wrong imports",
        "traceback",
        "hang",
        "bad exit",
        "leftovers",
    ]
    lines = []
    grand: Counter[str] = Counter()
    for family, counts in sorted(TOTALS.items()):
        grand.update(counts)
        lines.append(f"{family:>12}: " + ", ".join(f"{k} {counts.get(k, 0)}" for k in keys))
    if TOTALS:
        lines.append(f"{'all':>12}: " + ", ".join(f"{k} {grand.get(k, 0)}" for k in keys))
    return lines
