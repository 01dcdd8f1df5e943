"""A warm worker for the hostile-input tests: runs jobs read from stdin, one JSON per line.

Job kinds: `cli` runs `s2 ARGV` in-process (as the installed command would, signals included)
and reports its exit status, stdout, stderr and any traceback that escaped `main`; `call`
runs a reference function of `tests.fuzz_refs`. Each result is one line on stdout prefixed
with `RESULT_MARK`, so that anything a library prints there cannot be mistaken for a result.
The parent (tests/fuzz.py) kills a worker whose job runs past its time limit: a hang.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import sys
import time
import traceback
from typing import Any

os.environ.setdefault("TQDM_DISABLE", "1")

RESULT_MARK = "@@fuzz-result "


def run_cli(argv: list[str]) -> dict[str, Any]:
    from pipeline.cli import main

    out, err = io.StringIO(), io.StringIO()
    for handler in list(logging.root.handlers):  # main's basicConfig binds the current stderr
        logging.root.removeHandler(handler)
    tb = None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse: a usage error
            rc = exc.code if isinstance(exc.code, int) else 2
        except BaseException:
            tb = traceback.format_exc()
            rc = -1
    return {"rc": rc, "stdout": out.getvalue(), "stderr": err.getvalue(), "traceback": tb}


def run_call(fn: str, args: list[Any]) -> dict[str, Any]:
    from tests import fuzz_refs

    try:
        return {"value": getattr(fuzz_refs, fn)(*args), "traceback": None}
    except BaseException:
        return {"value": None, "traceback": traceback.format_exc()}


def main() -> None:
    import pipeline.cli  # noqa: F401 - warm: the imports are most of a command's start-up
    import tests.fuzz_refs  # noqa: F401

    print(RESULT_MARK + json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        job = json.loads(line)
        start = time.monotonic()
        cli = job["kind"] == "cli"
        result = run_cli(job["argv"]) if cli else run_call(job["fn"], job["args"])
        result["seconds"] = time.monotonic() - start
        print(RESULT_MARK + json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
