"""`s2 import lerobot`: a local LeRobot v3.0 dataset folder into an imported store (the same
`LerobotSourceConfig` a `kind: lerobot` source of params.yaml builds)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.options import FORCE_HELP, Groups, add_storage_options, storage_options
from pipeline.config import LerobotSourceConfig, parse_section


def register(groups: Groups) -> None:
    p = groups["import"].add_parser(
        "lerobot",
        help="import a local LeRobot v3.0 dataset folder into an imported zarr store",
        description="Import the episodes of a LeRobot v3.0 dataset folder (meta/info.json, "
        "data/, videos/) in order: RGB video and image features become cameras (decoded with "
        "PyAV), one-channel images per-frame maps, numeric features low-dim arrays, action the "
        "actions, each episode's tasks its instruction.",
    )
    p.add_argument("src", type=Path, metavar="DIR", help="the dataset folder")
    p.add_argument("out", type=Path, metavar="OUT.zarr", help="the output store")
    p.add_argument(
        "--camera",
        action="append",
        metavar="KEY",
        help="feature key of a camera to import, e.g. observation.images.front (repeatable; "
        "default: every RGB video or image feature)",
    )
    add_storage_options(p)
    p.add_argument(
        "--on-nonfinite",
        choices=["fail", "keep"],
        default="fail",
        help="NaN or inf in a state or action: refuse (default), or store them",
    )
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.set_defaults(func=_cmd_import_lerobot)


def lerobot_config(args: argparse.Namespace) -> LerobotSourceConfig:
    section = {
        "kind": "lerobot",
        "path": str(args.src),
        "cameras": args.camera,
        "on_nonfinite": args.on_nonfinite,
        "storage": storage_options(args),
    }
    return parse_section(LerobotSourceConfig, section, "lerobot import")


def _cmd_import_lerobot(args: argparse.Namespace) -> int:
    from pipeline.sources.lerobot import import_lerobot

    report = import_lerobot(lerobot_config(args), args.out, force=args.force, progress=True)
    print(f"wrote {args.out} ({report.summary()})")
    return 0
