"""`s2 export DATASET --to FORMAT OUT`: an assembled dataset in another trainer's layout
(docs/formats.md). The command is the library function (`pipeline.exports`) and nothing else:
each format's module is imported only when asked for."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.options import Groups
from pipeline.exports import FORMATS, export


def register(groups: Groups) -> None:
    p = groups["top"].add_parser(
        "export",
        help="write a dataset in diffusion_policy's, robomimic's or LeRobot's layout",
        description="Write an assembled dataset (data/datasets/<variant>.zarr) in the layout "
        "another trainer reads: diffusion-policy (a zarr-2 replay buffer, OUT.zarr), robomimic "
        "(an HDF5 file, OUT.hdf5) or lerobot (a LeRobot v3 dataset folder). The camera frames "
        "come from the imported store the dataset records. Written atomically; see "
        "docs/formats.md for each layout.",
    )
    p.add_argument("dataset", type=Path, help="an assembled dataset store")
    p.add_argument("--to", required=True, choices=list(FORMATS), dest="fmt", help="the format")
    p.add_argument("out", type=Path, help="the output (OUT.zarr, OUT.hdf5, or a folder)")
    p.add_argument(
        "--no-rgb",
        action="store_true",
        help="leave the camera frames out (the features, low-dim and actions only): for a "
        "dataset whose imported store is not here",
    )
    p.add_argument(
        "--fps",
        type=float,
        metavar="F",
        help="lerobot: the frame rate, where the source records none (a bag import and a "
        "robosuite file's control_freq do)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace OUT if it is an export of this format that s2-pipeline wrote "
        "(anything else is refused)",
    )
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    report = export(
        args.fmt,
        args.dataset,
        args.out,
        force=args.force,
        rgb=not args.no_rgb,
        fps=args.fps,
        progress=True,
    )
    print(f"wrote {args.out} ({report.summary()})")
    return 0
