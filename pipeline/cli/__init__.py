"""The `s2` command line: the shell around the command groups.

Every user-caused error (`S2Error`) becomes one line on stderr and exit status 2; `--debug`
shows the traceback instead. Each command group is a module that owns its options and
registers them (`register(groups)`), imported here plainly, so a broken module is an error at
start, never a command silently missing from `s2 --help`.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence

from pipeline import __version__, interrupts
from pipeline.cli import bags, check, core, export, lerobot, models, stages
from pipeline.cli.options import Groups
from pipeline.process import prepare_process

GROUPS = (core, bags, lerobot, models, stages, check, export)


def build_parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(
        prog="s2",
        description="s2-pipeline: import robot demonstrations, compute spatial-semantic features "
        "and build versioned zarr datasets for S²-Diffusion policies.",
    )
    top.add_argument("--version", action="version", version=f"s2-pipeline {__version__}")
    top.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = top.add_subparsers(dest="command", required=True, metavar="COMMAND")
    groups: Groups = {"top": sub}
    for name, helptext in [
        ("import", "import recordings into an imported zarr store"),
        ("sample", "write small synthetic recordings for demos and tests"),
    ]:
        p = sub.add_parser(name, help=helptext, description=helptext)
        groups[name] = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    for group in GROUPS:
        group.register(groups)
    return top


def main(argv: Sequence[str] | None = None) -> int:
    prepare_process()  # before any command starts torch
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    return interrupts.run_command(lambda: int(args.func(args) or 0), "s2", debug=args.debug)
