"""The one body of every DVC stage script (`stages/*.py`): parse, load params, call, report.

A stage is `python stages/<group>.py NAME --<input> PATH ... --out PATH [--<output> PATH]`,
NAME being the source, variant or experiment of its `foreach` entry and every path coming from
dvc.yaml. Each stage module defines its `STAGE`, a `Stage` spec: how to take NAME's validated
config section from params.yaml, and the library function that the `s2` command calls too,
`build(section, *inputs, out, *, force, progress, **outputs) -> Report`. The runner validates
the whole params.yaml, calls it, and prints one summary line; a known error (bad params, bad
input, missing weights, an unwritable folder) is one line on stderr and exit status 2, and a
signal stops it as it stops `s2` (`pipeline.interrupts.run_command`, shared). A stage script
imports its own stage module only, so its code dependencies are what that module imports.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

from pipeline import config
from pipeline.interrupts import run_command
from pipeline.stages.report import Report

C = TypeVar("C")
R = TypeVar("R", bound=Report)


@dataclass(frozen=True)
class Stage(Generic[C, R]):
    """A DVC stage group: NAME's config section, its input and output roles, and the call.

    `build(section, *inputs, out, force=True, progress=True, **outputs)` gets the input paths
    in the order of `inputs` and each further output (metrics and plots files DVC declares
    apart from the main output) by its role as a keyword.
    """

    group: str  # the stage group in dvc.yaml: "depth" for depth@<source>
    name_of: str  # what NAME is: "source", "variant", "experiment"
    section: Callable[[config.Params, str], C]
    build: Callable[..., R]
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    script: str = ""  # stages/<script>.py, when not the group's name

    def run(self, params: config.Params, name: str, paths: dict[str, Path], out: Path) -> R:
        cfg = self.section(params, name)
        extra = {role: paths[role] for role in self.outputs}
        ins = [paths[role] for role in self.inputs]
        return self.build(cfg, *ins, out, force=True, progress=True, **extra)


def main(stage: Stage[C, R], argv: Sequence[str] | None = None, doc: str | None = None) -> int:
    """Run `stage` as a DVC stage script: its command line, then the library call."""
    ap = argparse.ArgumentParser(
        prog=f"stages/{stage.script or stage.group}.py",
        description=doc,
        formatter_class=argparse.RawTextHelpFormatter,
    )
    ap.add_argument("name", help=f"the {stage.name_of}'s name in params.yaml")
    for role in stage.inputs:
        ap.add_argument(f"--{role}", type=Path, required=True, help=f"input {role} path")
    for role in stage.outputs:
        ap.add_argument(f"--{role}", type=Path, required=True, help=f"output {role} path")
    ap.add_argument("--out", type=Path, required=True, help="output store or folder")
    ap.add_argument("--params", type=Path, default=Path("params.yaml"))
    ap.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    label = f"{stage.group}@{args.name}"
    reports: list[Report] = []

    def run() -> int:
        params = config.load_params(args.params)
        paths = {role: getattr(args, role) for role in (*stage.inputs, *stage.outputs)}
        for path in [args.out, *(paths[role] for role in stage.outputs)]:
            path.parent.mkdir(parents=True, exist_ok=True)
        reports.append(stage.run(params, args.name, paths, args.out))
        return 0

    status = run_command(run, label, debug=args.debug)
    if status == 0:
        print(f"{label}: wrote {args.out} ({reports[0].summary()})")
    return status
