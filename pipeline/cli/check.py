"""`s2 check`: params.yaml validated as the stages validate it, for CI and pre-commit hooks.

The same function as the check stage of dvc.yaml (stages/check.py) and every stage script
(`pipeline.config.load_params`), so what it passes, `dvc repro` passes, and what it refuses
(one line, exit status 2), the check stage refuses before any other stage runs. It also
refuses what DVC's own parser meets before any stage can (an alias bomb), in well under a
second (docs/reliability.md#paramsyaml-and-variants).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.options import Groups
from pipeline.config import load_params


def register(groups: Groups) -> None:
    p = groups["top"].add_parser(
        "check",
        help="validate params.yaml as the stages do (for CI and pre-commit hooks)",
        description="Validate a params file as a whole, exactly as the check stage of dvc.yaml "
        "and every stage script do: a misspelt section or key, a wrong type, a value out of "
        "range or a broken reference is one line on stderr and exit status 2.",
    )
    p.add_argument("--params", type=Path, default=Path("params.yaml"), help="default params.yaml")
    p.set_defaults(func=_cmd_check)


def _cmd_check(args: argparse.Namespace) -> int:
    params = load_params(args.params)
    counts = {
        "sources": len(params.sources),
        "variants": len(params.variants),
        "experiments": len(params.experiments),
    }
    print(f"{args.params}: valid ({', '.join(f'{n} {k}' for k, n in counts.items())})")
    return 0
