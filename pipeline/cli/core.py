"""`s2 import hdf5`, `s2 sample hdf5` and `s2 inspect`: the HDF5 importer's and the stores'
own commands (the shell around every command group is `pipeline.cli`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import schema
from pipeline.cli.options import FORCE_HELP, Groups, add_storage_options, storage_options
from pipeline.config import Hdf5SourceConfig, parse_section
from pipeline.samples.instances import INSTANCES, TRAINING_INSTANCES, UNSEEN_INSTANCES

ATTR_WIDTH = 160  # inspect's text output cuts long attribute values to this many characters


def register(groups: Groups) -> None:
    _add_import_hdf5(groups)
    _add_inspect(groups)
    _add_sample_hdf5(groups)


def _add_import_hdf5(groups: Groups) -> None:
    p = groups["import"].add_parser(
        "hdf5",
        help="import a robomimic / RoboCasa HDF5 file into an imported zarr store",
        description="Import the demos of a robomimic-schema HDF5 file (RoboCasa's included) into "
        "a schema-v1 'imported' zarr store, demo by demo in numeric order. Images are kept "
        "as stored (uint8 RGB), low-dim observations and actions become float32.",
    )
    p.add_argument("src", type=Path, help="the .hdf5 file")
    p.add_argument("out", type=Path, help="the output store, e.g. data/imported/NAME.zarr")
    p.add_argument(
        "--camera",
        action="append",
        metavar="KEY",
        help="obs key of a camera to import (repeatable; default: every uint8 (T,H,W,3) obs key)",
    )
    p.add_argument(
        "--lowdim",
        action="append",
        metavar="KEY",
        help="obs key of a low-dim observation or map, or the path of a dataset inside obs "
        "groups, e.g. datagen_info/eef_pose/franka, stored as datagen_info.eef_pose.franka "
        "(repeatable; default: every other obs key, obs groups left out)",
    )
    p.add_argument("--filter-key", metavar="K", help="import only the demos of mask/K")
    add_storage_options(p)
    p.add_argument(
        "--on-nonfinite",
        choices=["fail", "keep"],
        default="fail",
        help="NaN or inf in actions or observations: refuse (default), or store them "
        "(the report counts them)",
    )
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.set_defaults(func=_cmd_import_hdf5)


def _add_inspect(groups: Groups) -> None:
    p = groups["top"].add_parser(
        "inspect",
        help="describe a store: kind, episodes, arrays, provenance",
        description="Print a store's kind, schema version, episodes and frames, each array's "
        "shape, dtype, chunks and shards, and the provenance attributes.",
    )
    p.add_argument("store", type=Path)
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument(
        "--verify",
        action="store_true",
        help="also read every chunk of every array, to find damaged data",
    )
    p.set_defaults(func=_cmd_inspect)


def _add_sample_hdf5(groups: Groups) -> None:
    p = groups["sample"].add_parser(
        "hdf5",
        help="write a small synthetic RoboCasa-layout HDF5 file (bowl-to-bowl scooping)",
        description="Write a synthetic RoboCasa-layout file: three 128x128 cameras (--size), "
        "each with the ground-truth depth and class segmentation robosuite renders on request, "
        "12-D actions, a language instruction per demo, a scripted spoon scooping granules from "
        "the full bowl into the empty one. The instances differ only in appearance (granules, "
        "bowls, table): the same seed gives the same motion. For demos, tests and the "
        "category-transfer benchmark.",
    )
    p.add_argument("out", type=Path)
    p.add_argument(
        "--instance",
        choices=list(INSTANCES),
        default="rice",
        help="what granules, bowls and table look like (default rice; training instances: "
        f"{', '.join(TRAINING_INSTANCES)}; unseen: {', '.join(UNSEEN_INSTANCES)})",
    )
    p.add_argument("--demos", type=int, default=6, help="number of demos (default 6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="steps per demo (default: the scripted expert's whole episode, 45 to 70 steps)",
    )
    p.add_argument(
        "--size", type=int, default=128, help="the cameras' side in pixels (default 128)"
    )
    p.add_argument("--compress", action="store_true", help="gzip the obs datasets")
    p.add_argument(
        "--force", action="store_true", help="replace OUT if it is a sample this command wrote"
    )
    p.set_defaults(func=_cmd_sample_hdf5)


def hdf5_config(args: argparse.Namespace) -> Hdf5SourceConfig:
    """The Hdf5SourceConfig the options describe, validated exactly as a `kind: hdf5` source
    of params.yaml: one set of ranges and defaults."""
    section = {
        "kind": "hdf5",
        "path": str(args.src),
        "cameras": args.camera,
        "lowdim": args.lowdim,
        "filter_key": args.filter_key,
        "on_nonfinite": args.on_nonfinite,
        "storage": storage_options(args),
    }
    return parse_section(Hdf5SourceConfig, section, "hdf5 import")


def _cmd_import_hdf5(args: argparse.Namespace) -> int:
    from pipeline.sources.hdf5 import import_hdf5

    import_hdf5(hdf5_config(args), args.out, force=args.force, progress=True)
    print(f"wrote {args.out}")
    return 0


def _cmd_sample_hdf5(args: argparse.Namespace) -> int:
    from pipeline.samples.hdf5 import write_sample_hdf5

    write_sample_hdf5(
        args.out,
        instance=args.instance,
        demos=args.demos,
        seed=args.seed,
        frames=args.frames,
        size=args.size,
        compress=args.compress,
        force=args.force,
    )
    print(f"wrote {args.out} (synthetic {args.instance} scooping, {args.demos} demos)")
    return 0


def describe(path: Path) -> dict[str, Any]:
    """What `s2 inspect` shows, as JSON-able data."""
    from pipeline.store import Store

    store = Store(path)
    arrays = {}
    for name, arr in store.iter_arrays():
        arrays[name] = {
            "shape": list(arr.shape),
            "dtype": "str" if arr.dtype.kind in "OTU" else str(arr.dtype),
            "chunks": list(arr.chunks),
            "shards": list(arr.shards) if arr.shards else None,
        }
    lengths = np.diff(np.concatenate([[0], store.episode_ends]))
    return {
        "path": str(path),
        "kind": store.kind,
        "schema_version": store.attrs.get("schema_version"),
        "episodes": store.n_episodes,
        "frames": store.n_frames,
        "episode_length": {"min": int(lengths.min()), "max": int(lengths.max())}
        if len(lengths)
        else None,
        "filter_keys": {k: len(v) for k, v in store.filter_keys().items()},
        "arrays": arrays,
        "attributes": store.attrs,
    }


def storage_lines(storage: Any, cameras: list[str]) -> list[str]:
    """How each camera array is stored, and for `images: auto` what it measured: the sizes of
    the candidates on the sample, smallest first (the store's `storage` attribute)."""
    lines = []
    for name, rec in (storage or {}).items() if isinstance(storage, dict) else ():
        camera = name.removeprefix(f"{schema.DATA}/") in cameras
        if not isinstance(rec, dict) or not (camera or "auto" in rec):
            continue  # low-dim arrays and maps: Blosc lz4 always
        how = "lossy" if rec.get("lossy") else "lossless"
        line = f"storage {name}: {rec.get('codec')}, {rec.get('chunk_rows')} frames a chunk, {how}"
        auto = rec.get("auto")
        if isinstance(auto, dict) and isinstance(auto.get("candidates"), dict):
            raw = auto.get("sample_raw_bytes") or 0
            sizes = sorted(auto["candidates"].items(), key=lambda kv: kv[1])
            shown = ", ".join(f"{k} {v / raw:.3f}" if raw else f"{k} {v} B" for k, v in sizes)
            line += (
                f"; auto chose {auto.get('chosen')} on {auto.get('sample_frames')} sample "
                f"frames (size / raw: {shown})"
            )
        lines.append(line)
    return lines


def _cmd_inspect(args: argparse.Namespace) -> int:
    from pipeline.store import Store

    info = describe(args.store)
    if args.verify:
        info["verified_bytes"] = Store(args.store).verify()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(
        f"{info['path']}: {info['kind']} store, schema v{info['schema_version']}, "
        f"{info['episodes']} episodes, {info['frames']} frames"
    )
    if info["episode_length"]:
        print(f"  episode length: {info['episode_length']['min']}..{info['episode_length']['max']}")
    for key, n in info["filter_keys"].items():
        print(f"  filter key {key}: {n} episodes")
    width = max((len(n) for n in info["arrays"]), default=0)
    for name, a in info["arrays"].items():
        shards = f" shards {tuple(a['shards'])}" if a["shards"] else ""
        print(
            f"  {name:<{width}}  {tuple(a['shape'])!s:<22} {a['dtype']:<8} "
            f"chunks {tuple(a['chunks'])}{shards}"
        )
    attrs = info["attributes"]
    for line in storage_lines(attrs.get("storage"), attrs.get("cameras") or []):
        print(f"  {line}")
    if "verified_bytes" in info:
        print(f"  verified: every chunk reads ({info['verified_bytes']} bytes)")
    print("  attributes (--json for all of them):")
    for key, value in info["attributes"].items():
        text = json.dumps(value)
        if len(text) > ATTR_WIDTH:  # e.g. a per-episode import report
            text = text[: ATTR_WIDTH - 3] + "..."
        print(f"    {key}: {text}")
    return 0
