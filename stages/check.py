"""DVC stage check: params.yaml validated as a whole before any other stage runs.

    python stages/check.py --out params.checked

Its dep is the whole params.yaml file (not keys of it), so any edit of the file runs it, and
it validates the file with the function every stage script and `s2 check` use
(`pipeline.config.load_params`): a misspelt section or key, which no stage's params list would
notice, stops `dvc repro` with one line on stderr, exit status 2, before any other stage. Every
other stage lists its output as a dep; that output is a file whose content never changes (it
is rewritten only when it differs), so a valid edit re-runs this and the stages that read the
edited keys, and nothing else.
"""

import argparse
import os
import sys
import tempfile
from pathlib import Path

from pipeline import config
from pipeline.interrupts import run_command

CHECKED = (
    "# Written by the check stage of dvc.yaml (stages/check.py) when params.yaml is valid. Every\n"
    "# stage depends on this file, so DVC checks params.yaml before any stage runs. Its content\n"
    "# never changes: commit it with dvc.lock.\n"
)


def write_checked(out: Path) -> None:
    """`out` holding CHECKED, written atomically, and only when it holds something else."""
    try:
        if out.read_text() == CHECKED:
            return
    except (OSError, UnicodeDecodeError):
        pass
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(CHECKED)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="stages/check.py", description=__doc__)
    ap.add_argument("--params", type=Path, default=Path("params.yaml"))
    ap.add_argument("--out", type=Path, required=True, help="the file every stage depends on")
    ap.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    args = ap.parse_args(argv)

    def run() -> int:
        config.load_params(args.params)
        write_checked(args.out)
        return 0

    return run_command(run, "check", debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
