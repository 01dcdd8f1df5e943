"""`s2 depth|segment|assemble`, `s2 variant add|list`, `s2 preview|view`: the variant pipeline by
hand.

The three build commands call the same library functions as the depth@, segment@ and assemble@
DVC stages, with the same sections of params.yaml (`--params`); an option given on the command
line replaces its key and is validated exactly as params.yaml is. `--local` runs the models in
this process instead of on Ray.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
from pathlib import Path
from typing import Any

from pipeline import config
from pipeline.cli.options import PICTURE_FORCE_HELP, Groups
from pipeline.config import Params


def _common(p: argparse.ArgumentParser, *, models: bool = True) -> None:
    p.add_argument(
        "--params",
        type=Path,
        help="params file whose sections to use (default: params.yaml if there is one, else "
        "the defaults)",
    )
    if models:
        p.add_argument(
            "--models-dir",
            type=Path,
            help="folder with detector/ segmenter/ depth/ (overrides models.dir)",
        )
        p.add_argument(
            "--local", action="store_true", help="run the models in this process, not on Ray"
        )
        p.add_argument(
            "--no-cache",
            action="store_true",
            help="compute every episode, neither reading nor filling the feature cache "
            "(as cache.enabled: false; the store is the same bytes either way)",
        )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace OUT if it is a store s2-pipeline wrote (anything else is refused)",
    )


def _method(p: argparse.ArgumentParser, section: str) -> None:
    p.add_argument(
        "--method",
        choices=["models", "ground_truth"],
        help=f"override {section}.method: ground_truth takes the source's own "
        f"{'depth maps' if section == 'depth' else 'segmentation'} (a simulator's) instead "
        "of running models",
    )


def register(groups: Groups) -> None:
    _add_depth(groups)
    _add_segment(groups)
    _add_assemble(groups)
    _add_variant(groups)
    _add_preview(groups)
    _add_view(groups)
    _add_cache(groups)


def _add_depth(groups: Groups) -> None:
    top = groups["top"]
    p = top.add_parser(
        "depth",
        help="Depth-Anything-V2 depth for every frame of an imported store (as depth@<source>)",
        description="Write a depth store: data/<camera>_depth (T,H,W) float16 in [0, 1] for "
        "every camera, normalised as depth.normalize says. Uses params.yaml's depth and models "
        "sections and runs on Ray (ray section, RAY_ADDRESS) unless --local.",
    )
    p.add_argument("imported", type=Path, help="an imported store")
    p.add_argument("out", type=Path, help="the output depth store")
    _method(p, "depth")
    _common(p)
    p.set_defaults(func=_cmd_depth)


def _add_segment(groups: Groups) -> None:
    top = groups["top"]
    p = top.add_parser(
        "segment",
        help="Grounded-SAM2 masks for every frame of an imported store (as segment@<variant>)",
        description="Write a mask store: data/<camera>_mask (T,H,W) uint8 (z_f x 255) and the "
        "detections behind it, for the prompt. Uses params.yaml's segment and models sections; "
        "options override single keys.",
    )
    p.add_argument("imported", type=Path, help="an imported store")
    p.add_argument("out", type=Path, help="the output mask store")
    p.add_argument("--prompt", required=True, help='classes separated by ".", e.g. "rice. bowl."')
    p.add_argument("--name", default="adhoc", help="variant name recorded in the store")
    p.add_argument(
        "--camera", action="append", metavar="KEY", help="camera (repeatable; default every camera)"
    )
    p.add_argument("--box-threshold", type=float, help="override segment.box_threshold")
    p.add_argument("--text-threshold", type=float, help="override segment.text_threshold")
    p.add_argument("--mode", help="override segment.mode: frame or track")
    p.add_argument("--redetect-every", type=int, help="override segment.redetect_every")
    _method(p, "segment")
    _common(p)
    p.set_defaults(func=_cmd_segment)


def _add_assemble(groups: Groups) -> None:
    top = groups["top"]
    p = top.add_parser(
        "assemble",
        help="build a spatial-semantic dataset from imported, depth and mask stores",
        description="Write a dataset store (as assemble@<variant>): data/<camera>_spatial_"
        "semantic (T,2,H,W) float16, mask then depth, low-dim, actions, episode meta, "
        "normalisation statistics and the provenance of every input.",
    )
    p.add_argument("out", type=Path, help="the output dataset store")
    p.add_argument("--imported", type=Path, required=True)
    p.add_argument("--depth", type=Path, required=True)
    p.add_argument("--mask", type=Path, required=True)
    _common(p, models=False)
    p.set_defaults(func=_cmd_assemble)


def _add_variant(groups: Groups) -> None:
    top = groups["top"]
    v = top.add_parser(
        "variant",
        help="add or list variants (a source seen through a prompt) in params.yaml",
        description="A variant is a source seen through a prompt; each has a segment@ and an "
        "assemble@ stage. `add` edits params.yaml in place, keeping its comments and order.",
    )
    sub = v.add_subparsers(dest="kind", required=True, metavar="ACTION")
    a = sub.add_parser(
        "add",
        help="add a variant",
        description="Add variants.NAME to params.yaml: the source of --from VARIANT (and its "
        "cameras), or --source S, with a new prompt. Then `dvc repro` runs only its stages.",
    )
    a.add_argument("name", help="the new variant's name ([a-z0-9][a-z0-9_-]*)")
    a.add_argument("--prompt", required=True, help='e.g. "cereal. bowl."')
    a.add_argument("--from", dest="from_variant", metavar="VARIANT", help="copy its source")
    a.add_argument("--source", help="a source of params.yaml (wins over --from)")
    a.add_argument("--camera", action="append", metavar="KEY", help="cameras (repeatable)")
    a.add_argument("--params", type=Path, default=Path("params.yaml"))
    a.add_argument("--force", action="store_true", help="replace an existing variant")
    a.set_defaults(func=_cmd_variant_add)
    ls = sub.add_parser(
        "list",
        help="list variants with their source, prompt and stage status",
        description="Every variant with its source, prompt and whether its segment@ and "
        "assemble@ stages are up to date (from `dvc status`), and how many episodes its "
        "depth@ and segment@ stages would compute now (the feature cache's misses; the "
        "weights are hashed once for that).",
    )
    ls.add_argument("--params", type=Path, default=Path("params.yaml"))
    ls.add_argument("--json", action="store_true")
    ls.add_argument("--no-status", action="store_true", help="skip asking DVC (faster)")
    ls.set_defaults(func=_cmd_variant_list)


def _add_cache(groups: Groups) -> None:
    c = groups["top"].add_parser(
        "cache",
        help="share the per-episode feature cache through the DVC remote",
        description="The feature cache (cache.dir) to and from a cache/ prefix of the DVC "
        "project's remote, through DVC's own filesystem (the remote's credentials and "
        "endpointurl serve both): only the entries missing on the other side are copied, each "
        "checked by its sha256 first; a damaged one is refused and said in one line. Run in "
        "the DVC project (docs/sharing.md).",
    )
    sub = c.add_subparsers(dest="kind", required=True, metavar="ACTION")
    for name, helptext in [
        ("push", "send the entries the remote lacks"),
        ("pull", "fetch the entries this cache lacks"),
        ("prune", "remove local entries no depth@ / segment@ stage names now"),
    ]:
        p = sub.add_parser(name, help=helptext, description=helptext)
        p.add_argument("--params", type=Path, default=Path("params.yaml"))
        if name != "prune":
            p.add_argument("--remote", help="a DVC remote's name (default: the project's)")
        p.set_defaults(func=_cmd_cache)


def _cmd_cache(args: argparse.Namespace) -> int:
    from pipeline.stages import cache_sync

    params = config.load_params(args.params)
    project = args.params.resolve().parent
    if args.kind == "prune":
        removed, kept = cache_sync.prune(params, project)
        print(f"removed {removed} feature cache entries no stage names, kept {kept}")
        return 0
    remote = cache_sync.open_remote(project, args.remote)
    with contextlib.chdir(project):  # a relative cache.dir is the project's
        sync = cache_sync.push if args.kind == "push" else cache_sync.pull
        report = sync(params, remote)
    print(report.summary())
    return 0


def _add_preview(groups: Groups) -> None:
    top = groups["top"]
    p = top.add_parser(
        "preview",
        help="RGB | mask | depth side by side, for a grid of frames (PNG) or an episode (MP4)",
        description="Draw what a store holds: RGB, the mask over RGB, and depth, per frame. "
        "STORE is a dataset (its RGB comes from the imported store it was built from), a mask "
        "or depth store, or an imported store. A grid of --frames frames to a .png, or with "
        "--episode N one episode to an .mp4.",
    )
    p.add_argument("store", type=Path)
    p.add_argument("--out", type=Path, required=True, help="OUT.png, or OUT.mp4 with --episode")
    p.add_argument("--frames", type=int, default=8, help="frames in the grid (default 8)")
    p.add_argument("--episode", type=int, help="write this episode as a video instead")
    p.add_argument("--fps", type=float, default=10.0, help="video frame rate (default 10)")
    p.add_argument("--camera", metavar="KEY", help="camera to show (default: the first)")
    p.add_argument(
        "--imported",
        type=Path,
        help="the imported store with the RGB frames, when not where the store's provenance says",
    )
    p.add_argument("--force", action="store_true", help=PICTURE_FORCE_HELP)
    p.set_defaults(func=_cmd_preview)


def _add_view(groups: Groups) -> None:
    top = groups["top"]
    p = top.add_parser(
        "view",
        help="one episode in Rerun: RGB, mask, depth, detections, state and actions over time",
        description="Show one episode of STORE in the Rerun viewer (rerun-sdk: pip install "
        "'s2-pipeline[view]'), laid out as LeRobot's dataset visualiser: an image entity per "
        "camera and channel, the detections' boxes and labels over the RGB, one scalar per "
        "state/action dimension, on frame_index and timestamp timelines. STORE is an imported "
        "store, a mask or depth store, or a dataset (RGB and vectors from the stores its "
        "provenance names). --save writes a .rrd recording instead of starting the viewer.",
    )
    p.add_argument("store", type=Path)
    p.add_argument("--episode", type=int, default=0, help="episode to show (default 0)")
    p.add_argument("--save", type=Path, metavar="OUT.rrd", help="write a recording, no viewer")
    p.add_argument("--fps", type=float, default=10.0, help="timestamp = frame / fps (default 10)")
    p.add_argument("--camera", metavar="KEY", help="show only this camera (default: all)")
    p.add_argument(
        "--imported",
        type=Path,
        help="the imported store with the RGB frames, when not where the store's provenance says",
    )
    p.add_argument(
        "--force", action="store_true", help="replace OUT.rrd if it is a Rerun recording"
    )
    p.set_defaults(func=_cmd_view)


def _params(args: argparse.Namespace) -> Params:
    params = config.params_or_defaults(args.params)
    if getattr(args, "models_dir", None) is not None:
        models = dataclasses.replace(params.models, dir=str(args.models_dir))
        params = dataclasses.replace(params, models=models)
    if getattr(args, "local", False):  # as `ray.enabled: false`: the stage's own thread rule
        params = dataclasses.replace(params, ray=dataclasses.replace(params.ray, enabled=False))
    if getattr(args, "no_cache", False):
        cache = dataclasses.replace(params.cache, enabled=False)
        params = dataclasses.replace(params, cache=cache)
    return params


def _cmd_depth(args: argparse.Namespace) -> int:
    from pipeline.stages.depth import build_depth

    params = _params(args)
    if args.method is not None:
        depth = {**config.to_dict(params.depth), "method": args.method}
        params = dataclasses.replace(
            params, depth=config.parse_section(config.DepthConfig, depth, "options")
        )
    cfg = config.depth_stage(params)
    report = build_depth(cfg, args.imported, args.out, force=args.force, progress=True)
    print(f"wrote {args.out} ({report.summary()})")
    return 0


def _cmd_segment(args: argparse.Namespace) -> int:
    from pipeline.stages.segment import build_masks

    params = _params(args)
    overrides = {
        k: v
        for k, v in (
            ("box_threshold", args.box_threshold),
            ("text_threshold", args.text_threshold),
            ("mode", args.mode),
            ("redetect_every", args.redetect_every),
            ("method", args.method),
        )
        if v is not None
    }
    segment = config.parse_section(
        config.SegmentConfig, {**config.to_dict(params.segment), **overrides}, "options"
    )
    config.check_name(args.name, "variant")
    config.check_prompt(args.prompt, "--prompt")
    cfg = config.SegmentStage(
        args.name, args.prompt, args.camera, segment, params.models, params.ray, params.cache
    )
    report = build_masks(cfg, args.imported, args.out, force=args.force, progress=True)
    print(f"wrote {args.out} ({report.summary()})")
    return 0


def _cmd_assemble(args: argparse.Namespace) -> int:
    from pipeline.stages.assemble import build_dataset
    from pipeline.store import Store

    _params(args)  # no section is read, but a --params that is no params file is refused
    mask = Store(args.mask, "mask")
    cfg = config.AssembleStage(
        str(mask.attrs.get("variant") or "adhoc"),
        str(mask.attrs.get("prompt") or ""),
        mask.attrs.get("params", {}).get("cameras"),
    )
    report = build_dataset(
        cfg, args.imported, args.depth, args.mask, args.out, force=args.force, progress=True
    )
    print(f"wrote {args.out} ({report.summary()})")
    return 0


def _cmd_variant_add(args: argparse.Namespace) -> int:
    from pipeline.config.edit import add_variant

    def imported_cameras(source: str) -> list[str] | None:
        """The cameras of the source's import (dvc.yaml's import@ output), when it is built."""
        from pipeline.errors import S2Error
        from pipeline.store import Store

        store = args.params.parent / "data" / "imported" / f"{source}.zarr"
        try:
            return Store(store, "imported").cameras() if store.is_dir() else None
        except S2Error:  # damaged or not an import: segment@ will say so; not checked here
            return None

    entry = add_variant(
        args.params,
        args.name,
        prompt=args.prompt,
        from_variant=args.from_variant,
        source=args.source,
        cameras=args.camera,
        force=args.force,
        source_cameras=imported_cameras,
    )
    print(f"added variants.{args.name} to {args.params}: {json.dumps(entry)}")
    print(f"`dvc repro` now builds segment@{args.name} and assemble@{args.name}")
    return 0


def _cmd_variant_list(args: argparse.Namespace) -> int:
    from pipeline.config.edit import list_variants

    rows = list_variants(args.params, with_status=not args.no_status)
    todo = {} if args.no_status else _to_compute(args.params)
    if args.json:
        out = []
        for r in rows:
            stages = (f"depth@{r.source}", f"segment@{r.name}")
            counts = {s: dataclasses.asdict(todo[s]) for s in stages if s in todo}
            out.append({**dataclasses.asdict(r), "to_compute": counts})
        print(json.dumps(out, indent=2))
        return 0
    width = max((len(r.name) for r in rows), default=4)
    for r in rows:
        cams = f" cameras {','.join(r.cameras)}" if r.cameras else ""
        print(f"{r.name:<{width}}  {r.source}  {r.prompt!r}{cams}  [{r.status}]")
        for stage in (f"depth@{r.source}", f"segment@{r.name}"):
            if stage in todo:
                print(f"{'':<{width}}    {todo[stage].text()}")
    return 0


def _to_compute(params_file: Path) -> dict[str, Any]:
    """Episodes each model stage would compute (feature cache misses), in a DVC project."""
    from pipeline.stages.status import model_stage_inputs, pending_episodes

    root = params_file.resolve().parent
    if not (root / ".dvc").is_dir():
        return {}
    try:
        inputs = model_stage_inputs(root)
    except Exception:  # dvc raises many kinds; the status line above says what DVC said
        return {}
    params = config.load_params(params_file)
    with contextlib.chdir(root):  # params' paths are the project's, as its stages see them
        return pending_episodes(params, inputs)


def _cmd_preview(args: argparse.Namespace) -> int:
    from pipeline.preview import PreviewSource, write_mp4, write_png

    if args.frames < 1:
        raise config.ConfigError(f"--frames is {args.frames}; it must be at least 1")
    source = PreviewSource(args.store, args.camera, args.imported)
    if args.episode is not None:
        n = write_mp4(source, args.out, args.episode, args.fps, force=args.force)
        print(f"wrote {args.out} (episode {args.episode}, {n} frames, {source.camera})")
    else:
        indices = write_png(source, args.out, args.frames, force=args.force)
        print(f"wrote {args.out} ({len(indices)} frames of {source.camera})")
    if source.rgb_store is None:
        print("note: no RGB (the imported store was not found; pass --imported PATH)")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from pipeline import view

    if not args.fps > 0:
        raise config.ConfigError(f"--fps is {args.fps}; it must be above 0")
    view.rerun()  # refuse before reading anything when rerun-sdk is missing
    source = view.ViewSource(args.store, args.camera, args.imported)
    if args.save is not None:
        s = view.save(source, args.save, args.episode, args.fps, force=args.force)
        what = f"wrote {args.save}"
    else:
        s = view.spawn(source, args.episode, args.fps)
        what = "sent to the Rerun viewer"
    print(f"{what} (episode {s.episode}, {s.frames} frames, {len(s.entities)} entities)")
    if all(src.rgb_store is None for src in source.sources):
        print("note: no RGB (the imported store was not found; pass --imported PATH)")
    return 0
