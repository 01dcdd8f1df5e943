"""The one body of every DVC stage script (`stages/*.py`): parse, load params, call, report.

A stage is `python stages/<stage>.py NAME --<input> STORE ... --out STORE`, NAME being the
source or variant of its `foreach` entry and every path coming from dvc.yaml. It validates the
whole params.yaml, takes its own section (`pipeline.config.*_stage`), calls the same library
function as the `s2` command, and prints one summary line; a known error (bad params, bad
input, missing weights, an unwritable folder) is one line on stderr and exit status 2, and a
signal stops it as it stops `s2` (`pipeline.interrupts.run_command`, shared).
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline import config
from pipeline.interrupts import run_command


@dataclass(frozen=True)
class Stage:
    """A stage's command line: NAME, one `--<role> PATH` per input, `--out PATH`; and the call.

    `run(params, name, paths, out)` returns a report with a `summary()` line; `paths` maps each
    input role, and each further output role (metrics and plots files DVC declares apart from
    the main output), to its path.
    """

    name_of: str  # what NAME is: "source", "variant", "experiment"
    inputs: tuple[str, ...]  # input roles, each a --<role> option
    run: Callable[[config.Params, str, dict[str, Path], Path], Any]
    label: str = ""  # the stage group in dvc.yaml, for messages (stages defined elsewhere)
    outputs: tuple[str, ...] = ()  # further output roles, each a --<role> option


def _import(params: config.Params, name: str, inputs: dict[str, Path], out: Path) -> Any:
    from pipeline.sources import import_source

    return import_source(config.source_stage(params, name), out, force=True, progress=True)


def _depth(params: config.Params, name: str, inputs: dict[str, Path], out: Path) -> Any:
    from pipeline.derived.depth import build_depth

    config.source_stage(params, name)
    return build_depth(
        config.depth_stage(params), inputs["imported"], out, force=True, progress=True
    )


def _segment(params: config.Params, name: str, inputs: dict[str, Path], out: Path) -> Any:
    from pipeline.derived.segment import build_masks

    cfg = config.segment_stage(params, name)
    return build_masks(cfg, inputs["imported"], out, force=True, progress=True)


def _assemble(params: config.Params, name: str, inputs: dict[str, Path], out: Path) -> Any:
    from pipeline.derived.assemble import build_dataset

    cfg = config.assemble_stage(params, name)
    return build_dataset(
        cfg, inputs["imported"], inputs["depth"], inputs["mask"], out, force=True, progress=True
    )


STAGES = {
    "import": Stage("source", (), _import),
    "depth": Stage("source", ("imported",), _depth),
    "segment": Stage("variant", ("imported",), _segment),
    "assemble": Stage("variant", ("imported", "depth", "mask"), _assemble),
}


def main(stage: str | Stage, argv: Sequence[str] | None = None, doc: str | None = None) -> int:
    """Run a stage of `STAGES` by name, or a `Stage` defined by a higher layer (the trainer's,
    which this module may not import), named by its `label`."""
    spec = STAGES[stage] if isinstance(stage, str) else stage
    stage = stage if isinstance(stage, str) else spec.label
    ap = argparse.ArgumentParser(
        prog=f"stages/{stage}.py", description=doc, formatter_class=argparse.RawTextHelpFormatter
    )
    ap.add_argument("name", help=f"the {spec.name_of}'s name in params.yaml")
    for role in spec.inputs:
        ap.add_argument(f"--{role}", type=Path, required=True, help=f"input {role} store")
    for role in spec.outputs:
        ap.add_argument(f"--{role}", type=Path, required=True, help=f"output {role} path")
    ap.add_argument("--out", type=Path, required=True, help="output store")
    ap.add_argument("--params", type=Path, default=Path("params.yaml"))
    ap.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    label = f"{stage}@{args.name}"
    reports: list[Any] = []

    def run() -> int:
        params = config.load_params(args.params)
        paths = {role: getattr(args, role) for role in (*spec.inputs, *spec.outputs)}
        for path in [args.out, *(paths[role] for role in spec.outputs)]:
            path.parent.mkdir(parents=True, exist_ok=True)
        reports.append(spec.run(params, args.name, paths, args.out))
        return 0

    status = run_command(run, label, debug=args.debug)
    if status == 0:
        print(f"{label}: wrote {args.out} ({reports[0].summary()})")
    return status
