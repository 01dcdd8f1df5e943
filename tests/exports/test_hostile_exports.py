"""Hostile input to `s2 export`: damaged datasets and hostile output places, for each format.
Every variant runs as a real `s2 export` in a fuzz worker (tests/fuzz.py): a clean one-line
refusal that leaves nothing at or beside the output, or an export whose every array equals the
dataset read with plain zarr (`fuzz_refs.export_matches`)."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests.exports.conftest import build_gt_dataset
from tests.fuzz import Pool, Tally, call_job, cli_job, cut, flip, verdict

FORMATS = {"diffusion-policy": "o.zarr", "robomimic": "o.hdf5"}


def _places(base: Path, dataset: Path) -> dict[str, Callable[[Path], Path]]:
    """Output places: each makes its folder's state and returns the output path."""

    def link(target: Path) -> Callable[[Path], Path]:
        def make(d: Path) -> Path:
            os.symlink(target, d / "o")
            return d / "o"

        return make

    def existing(content: bytes | None) -> Callable[[Path], Path]:
        def make(d: Path) -> Path:
            out = d / "o"
            if content is None:
                out.mkdir()
                (out / "notes.txt").write_text("mine")
            else:
                out.write_bytes(content)
            return out

        return make

    return {
        "dangling_link": link(base / "nowhere"),
        "link_to_dataset": link(dataset),
        "link_to_data_folder": link(dataset / "data"),
        "inside_dataset": lambda d: dataset / "data" / "o",
        "missing_folder": lambda d: d / "no" / "such" / "o",
        "foreign_file": existing(b"not an export"),
        "foreign_folder": existing(None),
        "hdf5_magic_file": existing(b"\x89HDF\r\n\x1a\n" + bytes(100)),
        "empty_folder": lambda d: (d / "o").mkdir() or d / "o",
        "newline_name": lambda d: d / "o\nx",
        "fifo": lambda d: os.mkfifo(d / "o") or d / "o",
    }


# What a place holds before the export, which a refusal must leave as it was.
PREEXISTING = {
    "dangling_link": "link",
    "link_to_dataset": "link",
    "link_to_data_folder": "link",
    "foreign_file": "file:not an export",
    "foreign_folder": "folder:notes.txt",
    "hdf5_magic_file": "file:108",
    "fifo": "fifo",
}


def _state(out: Path) -> str:
    if out.is_symlink():
        return "link"
    if out.is_dir():
        return "folder:" + ",".join(sorted(p.name for p in out.iterdir()))
    if out.is_fifo():
        return "fifo"
    data = out.read_bytes()
    magic = data.startswith(b"\x89HDF") and len(data) == 108
    return "file:108" if magic else f"file:{data.decode(errors='replace')}"


@pytest.mark.slow
def test_hostile_exports(tmp_path: Path, fuzz_pool: Pool) -> None:
    (tmp_path / "src").mkdir()
    dataset = build_gt_dataset(tmp_path / "src", demos=2, frames=5, size=24)
    rng = np.random.default_rng(18)
    files = sorted(p for p in dataset.rglob("*") if p.is_file())
    variants: list[tuple[str, Path]] = [("original", dataset)]
    for i in range(24):
        rel = files[int(rng.integers(0, len(files)))].relative_to(dataset)
        copy = tmp_path / "v" / f"d{i}" / "src"
        shutil.copytree(tmp_path / "src", copy, symlinks=True)
        f = copy / "ds.zarr" / rel
        f.write_bytes(cut(f.read_bytes(), rng) if i < 8 else flip(f.read_bytes(), rng))
        variants.append(
            (f"{'cut' if i < 8 else 'flip'}{i}-{str(rel).replace('/', '.')}", copy / "ds.zarr")
        )
    jobs, where = [], []
    for fmt, name in FORMATS.items():
        for label, ds in variants:
            out = ds.parent.parent / f"out-{fmt}" / name
            out.parent.mkdir(parents=True, exist_ok=True)
            jobs.append(cli_job("export", ds, "--to", fmt, out))
            where.append((f"{fmt}/{label}", ds, out, fmt))
        for label, make in _places(tmp_path, dataset).items():
            for force in ((), ("--force",)):
                d = tmp_path / "p" / fmt / (label + "".join(force))
                d.mkdir(parents=True)
                out = make(d)
                jobs.append(cli_job("export", dataset, "--to", fmt, out, *force))
                where.append((f"{fmt}/{label}{''.join(force)}", dataset, out, fmt))
    results = fuzz_pool.map(jobs)
    tally = Tally("export")
    exported = []
    for (label, ds, out, fmt), result in zip(where, results, strict=True):
        there = os.path.lexists(out) and label.split("/")[-1].split("--")[0] in PREEXISTING
        before = PREEXISTING.get(label.split("/")[-1].split("--")[0])
        kind = verdict(result, None if there or not out.parent.is_dir() else out)
        if kind == "refused" and there and _state(out) != before:
            kind = "leftovers"  # what was there is gone or changed
        if out.parent.is_dir() and list(out.parent.glob(f".{out.name}.partial-*")):
            kind = "leftovers"
        tally.add(label, kind, result)
        if kind == "imported":
            exported.append((label, ds, out, fmt))
    checks = fuzz_pool.map(
        [call_job("export_matches", ds, out, fmt) for _, ds, out, fmt in exported]
    )
    for (label, *_), result in zip(exported, checks, strict=True):
        if result.get("traceback") or not result["value"]["equal"]:
            tally.not_exact(label, (result.get("traceback") or result["value"]["why"])[-300:])
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 80
    assert sum(1 for label, *_ in exported if "original" in label) == 2
