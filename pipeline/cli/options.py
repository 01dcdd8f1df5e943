"""What the command groups share: the subparser groups they register into, the `--force`
help, and the `storage` options of `s2 import hdf5` and `s2 import bags`."""

from __future__ import annotations

import argparse
import typing
from typing import Any

from pipeline.config import ImageCodec, StorageConfig
from pipeline.errors import ConfigError

Groups = dict[str, Any]  # "top" -> top-level subparsers, "import"/"sample" -> their subparsers
FORCE_HELP = "replace OUT if it is a store s2-pipeline wrote (anything else is refused)"
PICTURE_FORCE_HELP = "replace OUT if it is a picture or video (anything else is refused)"


def add_storage_options(p: argparse.ArgumentParser) -> None:
    """The `storage` section of a source as options (docs/storage.md)."""
    p.add_argument(
        "--images",
        choices=typing.get_args(ImageCodec),
        help="how camera frames are stored: auto (default: the smallest lossless candidate on "
        "the source's first frames), jpegxl, delta-zstd, zstd, lz4, h264-lossless (lossless), "
        "h264 (lossy, camera frames only)",
    )
    p.add_argument("--crf", type=int, help="h264 quality, 0 (lossless) .. 51 (default 14)")
    p.add_argument("--chunk-frames", type=int, metavar="N", help="frames per chunk")


def storage_options(args: argparse.Namespace) -> dict[str, Any]:
    """The options `add_storage_options` defines, as a `storage` mapping (unset ones left out,
    so the section's defaults apply; validated with the section, as params.yaml is). `--crf`
    is the quality of a lossy codec (`codecs.LOSSY`): given with a lossless one, it would be
    ignored without a word, so it is refused."""
    from pipeline.store.codecs import LOSSY

    images = args.images or StorageConfig().images
    if args.crf is not None and images not in LOSSY:
        raise ConfigError(
            f"--crf {args.crf} sets the quality of a lossy codec (--images "
            f"{' or '.join(sorted(LOSSY))}), but the frames are stored with {images}, which is "
            "lossless and has no crf: leave --crf out, or add --images h264"
        )
    given = {"images": args.images, "crf": args.crf, "chunk_frames": args.chunk_frames}
    return {k: v for k, v in given.items() if v is not None}
