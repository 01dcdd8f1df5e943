"""Bag inputs that used to be taken silently, or that could block: each class is generated
(tests/fuzz.py's pattern) and every variant runs as `s2 import bags` in a fuzz worker.

- Joint names that cannot order a JointState's values: messages without names, with an
  empty or a repeated name (three formats, names missing from every message or one), and
  `--joint-names` lists that name nothing (`""`, `,`, a blank or repeated name). Unnamed
  messages import positionally only when `--joint-names` names them.
- Paths that are not regular files: FIFOs, sockets and character devices named as bags, given
  directly, through links or inside a folder of bags, and a ROS 2 bag whose metadata.yaml or
  storage file is one. Opening a FIFO blocks until a writer comes: each must be refused at
  once, naming it.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipeline.config import parse_params
from pipeline.errors import ConfigError
from tests.fuzz import Pool, Tally, cli_job, verdict
from tests.sources.bag_helpers import (
    ACTION,
    IMAGE,
    JOINTS,
    STATE,
    Rec,
    episode,
    write_bag,
)
from tests.sources.test_hostile_hdf5 import special_files

IMPORT = ["--fps", "10", "--image-topic", IMAGE, "--state-topic", STATE, "--action-topic", ACTION]
FORMATS = ("ros1", "sqlite3", "mcap")


def _write(dest: Path, fmt: str, recs: list[Rec]) -> Path:
    dest.mkdir(parents=True)
    return write_bag(dest / ("episode.bag" if fmt == "ros1" else "episode"), fmt, recs)


def _named(recs: list[Rec], which: str, names: list[str]) -> list[Rec]:
    """The JointState messages picked by `which` (all, first, middle, last) with `names`."""
    states = [i for i, r in enumerate(recs) if r.topic == STATE]
    picked = {
        "all": states,
        "first": states[:1],
        "middle": [states[len(states) // 2]],
        "last": states[-1:],
    }[which]
    out = list(recs)
    for i in picked:
        out[i] = replace(
            recs[i], build=lambda ts, ros1, b=recs[i].build: replace(b(ts, ros1), name=names)
        )
    return out


BAD_NAMES = {
    "unnamed_all": ("all", []),
    "unnamed_first": ("first", []),
    "unnamed_middle": ("middle", []),
    "unnamed_last": ("last", []),
    "repeated": ("all", [*JOINTS[:6], JOINTS[0]]),
    "empty_name": ("first", [*JOINTS[:6], ""]),
    "blank_name": ("middle", [" ", *JOINTS[1:]]),
}
BAD_LISTS = ["", ",", " ", "j0,,j1", "j0,j0", "j0, j0", "j0,", ",j0"]


def _arrays(path: Path) -> dict[str, np.ndarray]:
    group = zarr.open_group(path, mode="r")
    return {k: np.asarray(group[f"data/{k}"][...]) for k in group["data"].array_keys()}


@pytest.mark.slow
def test_joint_names_that_cannot_order_values(tmp_path: Path, fuzz_pool: Pool) -> None:
    recs = episode(seconds=1.0, cam_hz=10, joint_hz=40, cmd_hz=20).recs
    variants: list[tuple[str, Path, list[str], str]] = []  # name, bag, options, verdict wanted
    good: dict[str, Path] = {}
    for fmt in FORMATS:
        good[fmt] = _write(tmp_path / "good" / fmt, fmt, recs)
        for name, (which, names) in BAD_NAMES.items():
            bag = _write(tmp_path / name / fmt, fmt, _named(recs, which, names))
            variants.append((f"{fmt} {name}", bag, [], "refused"))
        unnamed = tmp_path / "unnamed_all" / fmt / good[fmt].name
        given = ["--joint-names", ",".join(JOINTS)]
        variants.append((f"{fmt} unnamed_all --joint-names", unnamed, given, "imported"))
    for listed in BAD_LISTS:
        variants.append(
            (f"--joint-names {listed!r}", good["mcap"], ["--joint-names", listed], "refused")
        )
    variants += [(f"reference {fmt}", good[fmt], [], "imported") for fmt in FORMATS]
    outs = [tmp_path / "out" / str(i) / "o.zarr" for i in range(len(variants))]
    for o in outs:
        o.parent.mkdir(parents=True)
    jobs = [
        cli_job("import", "bags", b, o, *IMPORT, *x)
        for (_, b, x, _), o in zip(variants, outs, strict=True)
    ]
    results = fuzz_pool.map(jobs)
    tally = Tally("bags joints")
    refs = {
        name.split()[1]: out
        for (name, *_), out in zip(variants, outs, strict=True)
        if name.startswith("reference")
    }
    for (name, _, extra, wanted), out, result in zip(variants, outs, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        last = result.get("stderr", "").strip().splitlines()[-1:] or [""]
        if kind != wanted:
            tally.failures.append(f"{tally.family}/{name}: {kind}, expected {wanted}: {last[0]}")
        elif kind == "refused" and "joint" not in last[0]:
            tally.failures.append(
                f"{tally.family}/{name}: refused, but not for its joints: {last[0]}"
            )
        elif kind == "imported" and extra:  # unnamed, named by --joint-names: as if named so
            got, want = _arrays(out), _arrays(refs[name.split()[0]])
            if sorted(got) != sorted(want) or any(
                not np.array_equal(got[k], want[k]) for k in want
            ):
                tally.not_exact(name, "differs from the import of the same bag with named joints")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 20


@pytest.mark.parametrize(
    ("names", "message"),
    [
        ([], r"sources.rec.joint_names is an empty list; name at least one, or leave it out"),
        (["a", ""], r"sources.rec.joint_names holds an empty name \(item 2 of 2\)"),
        (["a", "b", "a"], r"sources.rec.joint_names names 'a' twice"),
    ],
)
def test_joint_names_in_params_are_checked_when_read(names: list[str], message: str) -> None:
    """params.yaml is checked as a whole before any stage runs: the same rule as the option's."""
    source = {"kind": "bags", "path": "x", "fps": 10.0, "image_topic": IMAGE, "joint_names": names}
    with pytest.raises(ConfigError, match=f"^params.yaml: {message}$"):
        parse_params({"sources": {"rec": source}})


def _ros2_with_special(root: Path, good: Path, what: str) -> Path:
    """A folder holding a copy of the ROS 2 bag `good` whose metadata.yaml or storage file is
    a FIFO (made in place: copying a FIFO would open it, and block)."""
    bag = root / what.replace(" ", "_") / good.name
    shutil.copytree(good, bag)
    target = bag / "metadata.yaml" if what == "metadata" else next(bag.glob("*.mcap"))
    target.unlink()
    os.mkfifo(target)
    if what == "unlisted storage":
        (bag / "metadata.yaml").unlink()
    return bag


def test_special_files_as_bags(tmp_path: Path, fuzz_pool: Pool) -> None:
    recs = episode(seconds=1.0, cam_hz=10, joint_hz=40, cmd_hz=20).recs
    good = _write(tmp_path / "good", "mcap", recs)
    variants: list[tuple[str, Path]] = []
    for suffix in (".bag", ".mcap", ".db3"):
        specials = special_files(tmp_path / f"in{suffix}", [f"episode{suffix}"])
        for name, path in specials:  # devices given directly: once
            if "link to a" not in name and not (name == str(path) and suffix != ".bag"):
                variants.append((f"{name} ({suffix})", path))
        folder = tmp_path / f"folder{suffix}"
        folder.mkdir()
        shutil.copytree(good, folder / "good")
        fifo = next(p for n, p in specials if n.startswith("fifo") and "link" not in n)
        (folder / f"other{suffix}").symlink_to(fifo)
        variants.append((f"a folder holding a FIFO ({suffix})", folder))
    for what in ("metadata", "listed storage", "unlisted storage"):
        bag = _ros2_with_special(tmp_path / "ros2", good, what)
        variants.append((f"ros2 bag with a FIFO as its {what}", bag))
        variants.append((f"a folder holding a ros2 bag with a FIFO as its {what}", bag.parent))
    outs = [tmp_path / "out" / str(i) / "o.zarr" for i in range(len(variants))]
    for o in outs:
        o.parent.mkdir(parents=True)
    results = fuzz_pool.map(
        [
            cli_job("import", "bags", p, o, *IMPORT)
            for (_, p), o in zip(variants, outs, strict=True)
        ],
        timeout=20.0,
    )
    tally = Tally("bags special")
    for (name, _), out, result in zip(variants, outs, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        if kind != "refused":
            tally.failures.append(f"{tally.family}/{name}: {kind}, expected a refusal")
        elif "not a regular file" not in result["stderr"]:
            tally.failures.append(f"{tally.family}/{name}: refused, but: {result['stderr'][-300:]}")
        elif result["seconds"] > 5:
            tally.failures.append(f"{tally.family}/{name}: refused after {result['seconds']:.1f} s")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 20
