"""ROS1 / ROS2 bags in, an imported store out: one bag per episode, resampled to a fixed rate.

One bag is one episode: a ROS1 `.bag` file, a ROS2 bag folder (sqlite3 or mcap storage, zstd
file or message compression) or a bare `.db3` / `.mcap` file. Every bag is checked first
(topics, types, fields, first stamps), so most bad input fails before anything is written; the
episodes are then read one after another (`episode.py`) while the bags' files are hashed in the
background, and the store is committed whole, or not at all.
"""

from __future__ import annotations

import logging
import re
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline import schema
from pipeline.config import BagSourceConfig, parse_section
from pipeline.errors import ConfigError
from pipeline.sources.bags.clocks import choose_clock
from pipeline.sources.bags.episode import EpisodeReport, Episodes
from pipeline.sources.bags.fields import Vector
from pipeline.sources.bags.files import Bag, Stager, find_bags
from pipeline.sources.bags.frames import FrameSink
from pipeline.sources.bags.images import parse_size
from pipeline.sources.bags.reading import open_bag
from pipeline.sources.bags.streams import resolve_streams
from pipeline.sources.digest import BackgroundDigests, combined_sha256
from pipeline.store import StoreWriter
from pipeline.store.outputs import check_output

log = logging.getLogger(__name__)


@dataclass
class BagImportReport:
    """What an import did: the episodes, the bags' combined sha256, what each array holds."""

    out: Path
    episodes: list[EpisodeReport]
    sha256: str
    arrays: dict[str, Any]  # data/<name> -> topic, shape, field labels

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)

    @property
    def dropped(self) -> int:
        return sum(e.dropped for e in self.episodes)

    def summary(self) -> str:
        lost = sum(sum(e.lost.values()) for e in self.episodes)
        kept = sum(sum(e.nonfinite.values()) for e in self.episodes)
        extra = (f", {lost} unreadable messages" if lost else "") + (
            f", {kept} non-finite values kept" if kept else ""
        )
        return f"{len(self.episodes)} episodes, {self.frames} frames, {self.dropped} dropped{extra}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "dropped": self.dropped,
            "episodes": [asdict(e) for e in self.episodes],
            "arrays": self.arrays,
        }


def check_config(cfg: BagSourceConfig) -> None:
    """Reject a config that cannot work before any bag is read."""
    if not cfg.action_topic:
        raise ConfigError(
            "bags: no action topic: an imported store must have data/action (schema v1); pass "
            "--action-topic (params: action_topic), e.g. the end-effector velocity commands"
        )
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", cfg.image_key) or cfg.image_key in (
        "state",
        "action",
    ):
        raise ConfigError(f"bags: image_key {cfg.image_key!r} is not a usable array name")
    parse_size(cfg.size)
    for name in ("state_field", "action_field"):
        spec = getattr(cfg, name)
        if spec is not None and not all(t.strip() for t in spec.split("+")):
            raise ConfigError(f"bags: {name} {spec!r}: empty field in the '+'-joined list")


def import_bags(
    cfg: BagSourceConfig,
    out: str | Path,
    *,
    inputs: Sequence[Path] | None = None,
    force: bool = False,
    progress: bool = False,
) -> BagImportReport:
    """Import bags (files, ROS2 folders or source folders) as the episodes of one store.

    The importer shape every source kind shares (`pipeline.sources.import_source`): the
    source's config section, its inputs (`inputs`, default `cfg.path`: a bag or a folder of
    bags), the output path. Every bag is checked first (topics, types, fields, first stamps),
    so most bad input fails before anything is written; a failure later removes the partial
    store.
    """
    paths = [Path(p) for p in inputs] if inputs else [Path(cfg.path)]
    out = Path(out)
    cfg = parse_section(BagSourceConfig, asdict(cfg), "bags")  # one validation, flags or params
    check_config(cfg)
    check_output(out, inputs=paths, force=force)
    bags = find_bags(paths)
    with tempfile.TemporaryDirectory(prefix="s2-bags-") as tmp:
        stager = Stager(Path(tmp))
        grid = _check_bags(bags, cfg, stager)
        hasher = BackgroundDigests([f for bag in bags for f in bag.files], "a bag file")
        bar = tqdm(total=grid, desc="import bags", unit="frame", disable=not progress)
        try:
            result = _write(bags, out, cfg, stager, hasher, force=force, bar=bar)
        finally:
            hasher.close()
            bar.close()
    for episode in result.episodes:  # after the progress bar, so each is a line of its own
        for note in episode.warnings:
            log.warning("%s: %s", episode.name, note)
    log.info("%s: %s", out, result.summary())
    return result


def _check_bags(bags: list[Bag], cfg: BagSourceConfig, stager: Stager) -> int:
    """Every bag's topics, types, fields and first stamps, before anything is written; and
    the frames expected, for the progress bar."""
    probe = _vectors(cfg)
    grid = 0
    for bag in bags:
        with open_bag(bag, stager) as reader:
            choose_clock(reader, bag, resolve_streams(reader, bag, cfg, probe), cfg)
            grid += round(max(0, reader.duration) / 1e9 * cfg.fps) + 1
    return grid


def _vectors(cfg: BagSourceConfig) -> dict[str, Vector]:
    return {
        "state": Vector("state", cfg.state_field, cfg.joint_names),
        "action": Vector("action", cfg.action_field, cfg.joint_names),
    }


def _write(
    bags: list[Bag],
    out: Path,
    cfg: BagSourceConfig,
    stager: Stager,
    hasher: BackgroundDigests,
    *,
    force: bool,
    bar: tqdm,
) -> BagImportReport:
    inputs = [b.path for b in bags]
    with StoreWriter(out, "imported", force=force, inputs=inputs, storage=cfg.storage) as writer:
        episodes = Episodes(cfg, _vectors(cfg), FrameSink(writer, cfg), bar)
        reports, topics = _read_bags(bags, stager, episodes, writer)
        bar.total = bar.n  # the estimate from durations, corrected
        bar.refresh()
        arrays: dict[str, Any] = {
            cfg.image_key: {"topic": topics["image"], "shape": list(episodes.sink.shape or ())}
        }
        for role in ("state", "action"):
            if role in topics:
                arrays[role] = {"topic": topics[role], "fields": episodes.vectors[role].labels}
        writer.set_meta(schema.EPISODE_NAME, np.array([e.name for e in reports], dtype=str))
        digests = hasher.digests()
        for bag, episode in zip(bags, reports, strict=True):
            files = sorted(f.resolve() for f in bag.files)
            episode.sha256 = combined_sha256([digests[f] for f in files])
        sha256 = combined_sha256([digests[f] for f in hasher.files])
        result = BagImportReport(out, reports, sha256, arrays)
        writer.commit(
            schema.provenance(
                params=asdict(cfg),
                source={"kind": "bags", "paths": [str(b.path) for b in bags], "sha256": sha256},
                cameras=[cfg.image_key],
                import_report=result.to_dict(),
            )
        )
    return result


def _read_bags(
    bags: list[Bag], stager: Stager, episodes: Episodes, writer: StoreWriter
) -> tuple[list[EpisodeReport], dict[str, str]]:
    """Each bag as the store's next episode; the reports, and the topic of each role."""
    reports = []
    topics: dict[str, str] = {}
    for bag in bags:
        with open_bag(bag, stager) as reader:
            streams = resolve_streams(reader, bag, episodes.cfg, episodes.vectors)
            topics.update({r: s.topic for r, s in streams.items()})
            report = episodes.read(reader, bag, streams)
        writer.end_episode()
        if bag.note:
            report.warnings.insert(0, bag.note)
        reports.append(report)
    return reports, topics
