"""`s2 models download|tiny` and `s2 features`: getting models, and looking at their output.

Which models a command uses: `--models-dir D` (a folder with detector/, segmenter/, depth/, as
`s2 models tiny D` or `s2 models download --dir D` write it) wins; otherwise the `models`
section of params.yaml (`--params`, used when the file exists); otherwise the defaults.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.cli.options import PICTURE_FORCE_HELP, Groups
from pipeline.config import (
    DepthConfig,
    ModelsConfig,
    Params,
    SegmentConfig,
    flag,
    params_or_defaults,
    parse_section,
    to_dict,
)
from pipeline.errors import ConfigError, SourceError, StoreError, os_error_message

MODELS_HELP = (
    "Models are Hugging Face ids + revisions (params.yaml `models:`), loaded offline from the "
    "Hugging Face cache, or local directories. --models-dir D points all three at D/detector, "
    "D/segmenter and D/depth."
)


def register(groups: Groups) -> None:
    _add_models(groups)
    _add_features(groups)


def _add_models(groups: Groups) -> None:
    top = groups["top"]
    p = top.add_parser(
        "models",
        help="fetch the feature models, or build tiny smoke models",
        description="Manage the three feature models (Grounding DINO, SAM2, Depth-Anything-V2). "
        + MODELS_HELP,
    )
    sub = p.add_subparsers(dest="kind", required=True, metavar="ACTION")

    d = sub.add_parser(
        "download",
        help="download the models of params.yaml (or the defaults) from the Hugging Face Hub",
        description="Download the detector, segmenter and depth models named in params.yaml "
        "(defaults: IDEA-Research/grounding-dino-tiny, facebook/sam2.1-hiera-tiny, "
        "depth-anything/Depth-Anything-V2-Small-hf) where a network exists. Without --dir they "
        "go to the Hugging Face cache, where the stages find them offline; with --dir D to "
        "D/detector, D/segmenter, D/depth, for use with --models-dir D or `models: {dir: D}`.",
    )
    d.add_argument("--dir", type=Path, help="download into DIR/<role> instead of the HF cache")
    _params_arg(d)
    d.set_defaults(func=_cmd_download)

    t = sub.add_parser(
        "tiny",
        help="write randomly initialised tiny models of the same three classes (smoke tests)",
        description="Write DIR/detector, DIR/segmenter and DIR/depth: randomly initialised "
        "Grounding DINO, SAM2 and Depth-Anything models with tiny configs, their processors and "
        "an offline tokenizer, in seconds. They load exactly like real weights; everything "
        "built with them is marked smoke_models: true. Their masks and depth mean NOTHING.",
    )
    t.add_argument("dir", type=Path, help="output folder")
    t.add_argument("--seed", type=int, default=0, help="weight initialisation seed (default 0)")
    t.add_argument("--force", action="store_true", help="overwrite existing model folders")
    t.set_defaults(func=_cmd_tiny)


def _add_features(groups: Groups) -> None:
    top = groups["top"]
    f = top.add_parser(
        "features",
        help="draw RGB | mask with boxes | depth for a frame or a few frames of a store",
        description="Run the spatial-semantic encoder (Grounded-SAM2 mask + Depth-Anything-V2 "
        "depth) on a PNG/JPEG frame, or on a few frames of a store's camera array, and write a "
        "picture with one row per frame: RGB | fused mask with boxes and labels | normalised "
        "depth. " + MODELS_HELP,
    )
    f.add_argument("input", type=Path, help="an image file, or a zarr store with an RGB array")
    f.add_argument("--prompt", required=True, help='classes separated by ".", e.g. "rice. bowl."')
    f.add_argument("--out", type=Path, required=True, help="output PNG")
    f.add_argument("--models-dir", type=Path, help="folder with detector/ segmenter/ depth/")
    _params_arg(f)
    f.add_argument(
        "--frames",
        type=int,
        nargs="+",
        metavar="I",
        help="frame indices of a store (default: 4 spread over the store)",
    )
    f.add_argument("--camera", metavar="KEY", help="camera array of a store (default: the first)")
    f.add_argument("--box-threshold", type=float, help="override segment.box_threshold")
    f.add_argument("--text-threshold", type=float, help="override segment.text_threshold")
    f.add_argument("--device", help="override the device (auto, cpu, cuda, cuda:N)")
    f.add_argument("--force", action="store_true", help=PICTURE_FORCE_HELP)
    f.set_defaults(func=_cmd_features)


def _params_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        help="params file whose models/segment/depth sections to use (default: params.yaml "
        "if it exists, else the defaults)",
    )


def _params(path: Path | None) -> Params:
    """The given params file (which must be one), else ./params.yaml if there is one."""
    return params_or_defaults(path)


def _models(args: argparse.Namespace, params: Params) -> ModelsConfig:
    if getattr(args, "models_dir", None) is not None:
        return dataclasses.replace(params.models, dir=str(args.models_dir))
    return params.models


def _cmd_download(args: argparse.Namespace) -> int:
    from pipeline.features.models.loading import download

    models = _params(args.params).models
    for path in download(models, args.dir):
        print(f"ready: {path}")
    return 0


def _cmd_tiny(args: argparse.Namespace) -> int:
    from pipeline.features.models.tiny import write_tiny_models

    _quiet_transformers()
    paths = write_tiny_models(args.dir, seed=args.seed, force=args.force)
    for role, path in paths.items():
        print(f"wrote {role}: {path}")
    print(
        f"SMOKE MODELS: random weights, for tests and offline demos only; use them with "
        f"--models-dir {args.dir} or `models: {{dir: {args.dir}}}` in params.yaml"
    )
    return 0


def _quiet_transformers() -> None:
    import transformers

    transformers.utils.logging.disable_progress_bar()
    transformers.utils.logging.set_verbosity_error()


def read_image(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except UnidentifiedImageError:
        raise SourceError(f"{path}: not an image (PNG, JPEG, ...) that can be read") from None
    except OSError as exc:
        raise SourceError(f"cannot read the image: {os_error_message(exc, path)}") from None


def read_store_frames(
    path: Path, camera: str | None, frames: list[int] | None
) -> tuple[np.ndarray, list[int], str]:
    """A few RGB frames of a store's camera array (uint8 (T,H,W,3))."""
    from pipeline.store import Store

    store = Store(path)
    cams = store.cameras()
    if camera is None:
        if not cams:
            raise StoreError(f"{path}: has no (T,H,W,3) uint8 camera array")
        camera = cams[0]
    elif camera not in cams:
        raise StoreError(f"{path}: no camera array {camera!r}; it has {', '.join(cams) or 'none'}")
    n = store.n_frames
    if n == 0:
        raise StoreError(f"{path}: has no frames to look at")
    if frames is None:
        frames = sorted({int(i) for i in np.linspace(0, n - 1, min(4, n))})
    bad = [i for i in frames if not 0 <= i < n]
    if bad:
        raise ConfigError(f"--frames {bad[0]} is out of range: {path}:{camera} has {n} frames")
    return store.frames(camera, frames), frames, camera


def check_picture_path(out: Path, source: Path, force: bool = False) -> None:
    """Before any model runs: a folder to write into, a format PIL writes, not the input, and
    an existing picture only with --force (`check_output`, the one rule)."""
    from PIL import Image

    from pipeline.store.outputs import PICTURE, check_inputs, check_output, is_picture

    check_inputs(out, [source])
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a folder; give a file name such as {out / 'look.png'}")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: folder {out.parent} does not exist")
    fmt = Image.registered_extensions().get(out.suffix.lower())
    if fmt is None or fmt not in Image.SAVE:
        raise ConfigError(
            f"--out {out}: {out.suffix or 'no extension'} is not a picture format that can be "
            "written; use .png or .jpg"
        )
    check_output(out, inputs=[source], force=force, owned=is_picture, what=PICTURE)


def _cmd_features(args: argparse.Namespace) -> int:
    from pipeline.features.encoder import SpatialSemanticEncoder

    _quiet_transformers()
    params = _params(args.params)
    check_picture_path(args.out, args.input, args.force)
    flags = {"box_threshold": args.box_threshold, "text_threshold": args.text_threshold}
    given = {k: v for k, v in [*flags.items(), ("device", args.device)] if v is not None}
    # The same validation as params.yaml's segment/depth sections: one set of ranges.
    segment = parse_section(
        SegmentConfig, {**to_dict(params.segment), **given}, "s2 features", label=flag
    )
    device = {"device": args.device} if args.device is not None else {}
    depth = parse_section(
        DepthConfig, {**to_dict(params.depth), **device}, "s2 features", label=flag
    )
    if (args.input / "zarr.json").is_file():
        frames, index, camera = read_store_frames(args.input, args.camera, args.frames)
        names = [f"{camera}[{i}]" for i in index]
    else:
        if args.frames or args.camera:
            raise ConfigError("--frames and --camera apply to a store, not to an image file")
        frames, names = read_image(args.input)[None], [args.input.name]
    encoder = SpatialSemanticEncoder(_models(args, params), segment, depth)
    smoke = encoder.smoke()  # which says so, once, as a warning
    try:
        result = encoder.masks(frames, args.prompt)
        z_d = encoder.depth(frames)
    except SourceError as exc:  # frames the models cannot take: say where they came from
        raise SourceError(f"{args.input}: {exc}") from exc
    picture = render(frames, result.mask, z_d, result, smoke=smoke)
    from pipeline.store.outputs import PICTURE, claim_output, is_picture

    claim = claim_output(
        args.out,
        inputs=[args.input],
        force=args.force,
        owned=is_picture,
        what=PICTURE,
        suffix=args.out.suffix,
    )
    with claim:  # written whole into a partial sibling, renamed into place
        picture.save(claim.tmp)
        claim.commit()
    for i, name in enumerate(names):
        det = result.detections(i)
        found = ", ".join(
            f"{_label(result.classes, int(lab))} {score:.2f}"
            for lab, score in zip(det.labels, det.scores, strict=True)
        )
        print(f"{name}: {len(det)} detections{': ' + found if found else ''}")
    print(f"wrote {args.out}" + (" (SMOKE MODELS: not meaningful)" if smoke else ""))
    return 0


def _label(classes: list[str], index: int) -> str:
    return classes[index] if 0 <= index < len(classes) else "?"


def render(
    frames: np.ndarray, mask: np.ndarray, depth: np.ndarray, result: Any, *, smoke: bool
) -> Any:
    """One row per frame: RGB | RGB dimmed with the mask in red, boxes and labels | depth."""
    from PIL import Image, ImageDraw

    from pipeline.preview import colorize, overlay

    n, h, w = frames.shape[:3]
    scale = max(1, -(-256 // h))  # small camera frames are enlarged so labels stay legible
    sh, sw = h * scale, w * scale
    banner = 14 if smoke else 0
    canvas = Image.new("RGB", (3 * sw, n * sh + banner), (0, 0, 0))
    draw = ImageDraw.Draw(canvas)
    if smoke:
        draw.text((2, 1), "SMOKE MODELS - NOT MEANINGFUL", fill=(255, 64, 64))
    for i in range(n):
        panels = [frames[i], overlay(frames[i], mask[i]), colorize(depth[i])]
        y0 = banner + i * sh
        for j, panel in enumerate(panels):
            im = Image.fromarray(panel).resize((sw, sh), Image.Resampling.NEAREST)
            canvas.paste(im, (j * sw, y0))
        det = result.detections(i)
        for box, lab, score in zip(det.boxes, det.labels, det.scores, strict=True):
            x0, y1, x1, y2 = (float(v) * scale for v in box)
            x0, x1 = x0 + sw, x1 + sw
            draw.rectangle([x0, y0 + y1, x1, y0 + y2], outline=(255, 255, 0))
            label = f"{_label(result.classes, int(lab))} {score:.2f}"
            draw.text((x0 + 2, y0 + y1 + 1), label, fill=(255, 255, 0))
    return canvas
