"""`s2 import bags`, `s2 bags info` and `s2 sample bags`: the command line of the bag importer.

The import options build the same `BagSourceConfig` a `kind: bags` source in params.yaml
does, so the command line and the DVC stage share one code path.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pipeline.cli.options import Groups, add_storage_options, storage_options
from pipeline.config import BagSourceConfig, flag, parse_section
from pipeline.errors import SourceError
from pipeline.samples.instances import INSTANCES

_FIELDS_HELP = (
    "'+'-joined fields that make the vector (default: by type). JointState: position, "
    "velocity, effort, ordered by --joint-names; TwistStamped: linear+angular; PoseStamped: "
    "position+orientation; Float64MultiArray: data; any message: dotted paths to numeric "
    "fields, e.g. wrench.force"
)

_IMPORT_DESCRIPTION = """\
Import ROS1 .bag files, ROS2 bag folders (sqlite3 or mcap, zstd compression included) and
bare .db3 / .mcap files as the episodes of one schema-v1 'imported' store, resampled to a
fixed rate. A folder without metadata.yaml is a folder of bags, imported in natural name
order. Images become data/<image-key> (uint8 RGB), state and action vectors data/state and
data/action (float32). Nothing is written when a bag cannot be imported.
"""

_IMPORT_EPILOG = """\
clocks: 'header' aligns on header.stamp (when the data was captured), 'log' on the time the
recorder received each message. A stream without a header, or with an invalid stamp (0, or
nanoseconds >= 1e9) in its first message, puts the episode on log time with a warning
(--on-bad-stamp fail refuses instead).

grid: frames are taken every 1/FPS s from the first instant every stream has a message to the
last message; each stream contributes its latest message at or before the frame time. A stream
whose latest message is older than --tolerance makes a gap: the frame is dropped (counted in the
report) or, with --on-gap fail, the import stops.

example:
  s2 bags info data/raw/scoop_bags
  s2 import bags data/raw/scoop_bags data/imported/scoop_bags.zarr --fps 10 \\
      --image-topic /camera/color/image_raw --state-topic /franka/joint_states \\
      --action-topic /servo/ee_velocity_cmd
"""


def register(groups: Groups) -> None:
    _add_import_bags(groups)
    _add_bags_info(groups)
    _add_sample_bags(groups)


def _add_import_bags(groups: Groups) -> None:
    """`s2 import bags`: one option per key of a bags source (long, as that section is)."""
    p = groups["import"].add_parser(
        "bags",
        help="import ROS1 / ROS2 bags (one per episode) into an imported zarr store",
        description=_IMPORT_DESCRIPTION,
        epilog=_IMPORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("paths", nargs="+", type=Path, metavar="PATH", help="bags or folders of bags")
    p.add_argument("out", type=Path, metavar="OUT.zarr", help="the output store")
    p.add_argument(
        "--image-topic", required=True, metavar="T", help="sensor_msgs Image or CompressedImage"
    )
    p.add_argument("--state-topic", metavar="T", help="proprioception (optional): data/state")
    p.add_argument(
        "--action-topic",
        metavar="T",
        help="commands: data/action (required; the schema needs actions)",
    )
    p.add_argument("--fps", type=float, required=True, metavar="F", help="output frame rate")
    p.add_argument("--size", metavar="HxW", help="resize images to H x W (default: as recorded)")
    p.add_argument(
        "--image-key", default="eye_in_hand_image", metavar="KEY", help="image array name"
    )
    p.add_argument("--state-field", metavar="F", help=f"state fields: {_FIELDS_HELP}")
    p.add_argument("--action-field", metavar="F", help="action fields, as --state-field")
    p.add_argument(
        "--joint-names",
        metavar="A,B,...",
        help="JointState order, and the names of unnamed joints in the order they are "
        "published (default: as in the first message); messages lacking any of these joints "
        "are skipped",
    )
    p.add_argument("--clock", choices=["header", "log"], default="header", help="clock to align on")
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.5,
        metavar="S",
        help="seconds a stream may be stale at a frame (default 0.5)",
    )
    p.add_argument("--on-gap", choices=["drop", "fail"], default="drop", help="a stale stream")
    p.add_argument(
        "--on-bad-stamp", choices=["log", "fail"], default="log", help="an invalid header stamp"
    )
    add_storage_options(p)
    p.add_argument(
        "--on-nonfinite",
        choices=["fail", "keep"],
        default="fail",
        help="NaN or inf in a state or action: refuse (default), or store (counted in the report)",
    )
    p.add_argument(
        "--on-lost-messages",
        choices=["fail", "import"],
        default="fail",
        help="a bag whose index declares more messages than can be read: refuse (default), or "
        "import what can be read (the report counts what was lost)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace OUT if it is a store s2-pipeline wrote (anything else is refused)",
    )
    p.set_defaults(func=_cmd_import)


def _add_bags_info(groups: Groups) -> None:
    bags = groups["top"].add_parser(
        "bags",
        help="look into ROS1 / ROS2 bags: topics, types, rates, stamps",
        description="Look into ROS1 / ROS2 bags.",
    )
    sub = bags.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = sub.add_parser(
        "info",
        help="topics, types, counts, rates and stamps of each bag",
        description="For each bag: its format, duration and, per topic, the message type, "
        "count, rate, time span, whether it has header stamps, how far they lag log time, how "
        "many are invalid, and for image topics the encoding and size (every message is read "
        "once). Use it to pick the "
        "topics and the clock for `s2 import bags`.",
    )
    p.add_argument("paths", nargs="+", type=Path, metavar="PATH", help="bags or folders of bags")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_cmd_info)


def _add_sample_bags(groups: Groups) -> None:
    p = groups["sample"].add_parser(
        "bags",
        help="write synthetic teleoperation bags (bowl-to-bowl scooping)",
        description="Write scooping episodes as bags: a 128x128 wrist camera at 10 Hz on "
        "/camera/color/image_raw (raw rgb8 and JPEG), 7-joint states at 100 Hz on "
        "/franka/joint_states and end-effector velocity commands (TwistStamped) at 50 Hz on "
        "/servo/ee_velocity_cmd, rotating over ROS1, ROS2 sqlite3 and ROS2 mcap. For demos "
        "and tests.",
    )
    p.add_argument("out", type=Path, metavar="DIR", help="folder for the bags (created)")
    p.add_argument(
        "--instance",
        choices=list(INSTANCES),
        default="rice",
        help="what granules, bowls and table look like; the motion is the same (default rice)",
    )
    p.add_argument("--episodes", type=int, default=6, help="number of episodes (default 6)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--force", action="store_true", help="replace the bags in DIR")
    p.set_defaults(func=_cmd_sample)


def config_from_args(args: argparse.Namespace) -> BagSourceConfig:
    """The BagSourceConfig the options describe (`path` names the first input, for the record),
    validated exactly as a `kind: bags` source of params.yaml: one set of ranges and defaults."""
    given = args.joint_names  # "" is an empty list, refused as params.yaml's `[]` is
    joints = None if given is None else [j.strip() for j in given.split(",")] if given else []
    section = {
        "kind": "bags",
        "path": str(args.paths[0]),
        "joint_names": joints,
        "storage": storage_options(args),
        **{
            key: getattr(args, key)
            for key in (
                "fps",
                "image_topic",
                "state_topic",
                "action_topic",
                "image_key",
                "state_field",
                "action_field",
                "size",
                "clock",
                "tolerance",
                "on_gap",
                "on_bad_stamp",
                "on_nonfinite",
                "on_lost_messages",
            )
        },
    }
    return parse_section(BagSourceConfig, section, "s2 import bags", label=flag)


def _cmd_import(args: argparse.Namespace) -> int:
    from pipeline.sources.bags import import_bags

    report = import_bags(
        config_from_args(args), args.out, inputs=args.paths, force=args.force, progress=True
    )
    for e in report.episodes:
        print(f"  {e.name}: {e.frames} frames, {e.dropped} dropped, {e.clock} clock")
    print(
        f"wrote {args.out} ({len(report.episodes)} episodes, {report.frames} frames, "
        f"{report.dropped} dropped)"
    )
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from pipeline.sources.bags import bag_info

    infos = bag_info(args.paths)
    if args.json:
        print(json.dumps(infos, indent=2))
    else:
        for info in infos:
            _print_info(info)
    broken = [i["name"] for i in infos if i["duration_s"] is None]
    if broken:
        raise SourceError(f"cannot read {', '.join(broken)} (see the notes above)")
    damaged = [i["name"] for i in infos if i.get("lost")]
    if damaged:
        raise SourceError(
            f"{', '.join(damaged)}: the index declares messages that cannot be read (see the "
            "notes above); `s2 import bags` refuses such bags unless --on-lost-messages import"
        )
    return 0


def _print_info(info: dict[str, Any]) -> None:
    span = f"{info['duration_s']:.2f} s" if info["duration_s"] is not None else "unreadable"
    print(
        f"{info['name']}  ({info['format']}, {info['path']})  {span}, {info['messages']} messages"
    )
    width = max((len(t["topic"]) for t in info["topics"]), default=0)
    tw = max((len(str(t["type"])) for t in info["topics"]), default=0)
    for t in info["topics"]:
        rate = f"{t['rate_hz']:8.2f} Hz" if t.get("rate_hz") else " " * 11
        extra = []
        if t.get("header"):
            lag = t.get("stamp_lag_s")
            extra.append(f"stamps lag {lag:.3f} s" if lag is not None else "stamps invalid")
            if t.get("bad_stamps"):
                extra.append(f"{t['bad_stamps']} invalid stamps")
        elif "header" in t:
            extra.append("no header")
        if t.get("image"):
            extra.append(t["image"])
        name, kind = f"{t['topic']:<{width}}", f"{t['type']!s:<{tw}}"
        print(f"  {name}  {kind}  {t['count']:>7}  {rate}  {', '.join(extra)}".rstrip())
    for note in info["notes"]:
        print(f"  note: {note}")


def _cmd_sample(args: argparse.Namespace) -> int:
    from pipeline.samples.bags import write_sample_bags

    paths = write_sample_bags(
        args.out, instance=args.instance, episodes=args.episodes, seed=args.seed, force=args.force
    )
    print(f"wrote {len(paths)} bags to {args.out} (synthetic {args.instance} scooping)")
    return 0
