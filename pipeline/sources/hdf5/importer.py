"""robomimic-schema HDF5 files (RoboCasa's, robosuite's, LIBERO's): import into a store.

The layout is read in `layout.py` and the import decided, and checked across every demo, in
`plan.py` before the first frame is written, so bad input fails fast; images are then streamed
here in blocks, so memory stays bounded whatever the file's size. Every access to the file goes
through `access.py`, which names what it found when it is not what the layout needs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from pipeline import schema
from pipeline.config import Hdf5SourceConfig, to_dict
from pipeline.errors import SourceError
from pipeline.sources.digest import BackgroundDigests
from pipeline.sources.hdf5 import access as h5
from pipeline.sources.hdf5.layout import synthetic
from pipeline.sources.hdf5.plan import Plan, Read, plan_import
from pipeline.sources.nonfinite import NonFinite
from pipeline.store import StoreWriter
from pipeline.store.outputs import check_output

REPORTED = ("nonfinite", "filters", "warnings")  # the report's fields kept in import_report


@dataclass
class Hdf5ImportReport:
    """What an import did, for the command line and the store's attributes."""

    episodes: int = 0
    frames: int = 0
    cameras: list[str] = field(default_factory=list)
    lowdim: list[str] = field(default_factory=list)
    maps: list[str] = field(default_factory=list)
    nonfinite: dict[str, int] = field(default_factory=dict)  # values stored (on_nonfinite: keep)
    filters: dict[str, dict[str, Any]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> str:
        extra = f", {sum(self.nonfinite.values())} non-finite values kept" if self.nonfinite else ""
        return f"{self.episodes} episodes, {self.frames} frames{extra}"


def import_hdf5(
    cfg: Hdf5SourceConfig,
    out: str | Path,
    *,
    inputs: Sequence[Path] | None = None,
    force: bool = False,
    progress: bool = False,
) -> Hdf5ImportReport:
    """Import a robomimic / RoboCasa / LIBERO HDF5 file into an 'imported' store at `out`.

    The importer shape every source kind shares (`pipeline.sources.import_source`): the
    source's config section, its input (`inputs`, default `cfg.path`), the output path.
    Cameras keep their obs key names and stay uint8 as stored; low-dim observations, maps and
    actions become float32 where they hold floats and keep their integer type otherwise.
    Raises SourceError / StoreError on bad input, in which case nothing is written.
    """
    if inputs is not None and len(inputs) != 1:
        raise SourceError(f"an HDF5 source is one file; got {len(inputs)} inputs")
    src, out = Path(inputs[0] if inputs else cfg.path), Path(out)
    check_output(out, inputs=[src], force=force)
    with h5.open_file(src) as f, contextlib.closing(BackgroundDigests([src], str(src))) as digest:
        with h5.reading(src, "the file's layout"):
            plan = plan_import(src, f, cfg)
        report = Hdf5ImportReport(
            cameras=plan.cameras, lowdim=plan.lowdim, maps=plan.maps, filters=plan.filter_report
        )
        finite = NonFinite(cfg.on_nonfinite)
        with StoreWriter(out, "imported", force=force, inputs=[src], storage=cfg.storage) as writer:
            _write_demos(src, f, plan, writer, finite, progress)
            report.nonfinite = finite.report()
            report.warnings = plan.notes
            sha256 = digest.digests()[src.resolve()]
            writer.commit(_provenance(cfg, src, sha256, synthetic(src, f), plan, report))
    report.episodes, report.frames = len(plan.demos), sum(plan.lengths)
    return report


def _provenance(
    cfg: Hdf5SourceConfig,
    src: Path,
    sha256: str,
    is_synthetic: bool,
    plan: Plan,
    report: Hdf5ImportReport,
) -> dict[str, Any]:
    source = {
        "kind": "hdf5",
        "path": str(src),
        "sha256": sha256,
        "env_args": plan.env_args,
        "synthetic": is_synthetic,
    }
    return schema.provenance(
        params=to_dict(cfg),
        source=source,
        cameras=plan.cameras,
        lowdim=plan.lowdim,
        maps=plan.maps,
        import_report={
            **{k: v for k, v in asdict(report).items() if k in REPORTED},
            "obs_paths": plan.paths,  # array -> obs path, where they differ (obs groups)
        },
    )


def _no_check(rows: np.ndarray, start: int) -> None:
    """Camera frames: uint8, nothing to check."""


def _write_demos(
    src: Path,
    f: h5py.File,
    plan: Plan,
    writer: StoreWriter,
    finite: NonFinite,
    progress: bool,
) -> None:
    for key in plan.cameras:
        writer.add_array(key, plan.shapes[key][0], np.uint8)
    for key in plan.lowdim + plan.maps:
        writer.add_array(key, plan.shapes[key][0], plan.shapes[key][1])
    writer.add_array("action", plan.action_shape, np.float32)
    bar = tqdm(
        total=sum(plan.lengths), unit="frame", desc=f"import {src.name}", disable=not progress
    )
    data = f["data"]
    with bar:  # closed before an error is printed, so the message starts its own line
        for name, n, reads in zip(plan.demos, plan.lengths, plan.reads, strict=True):
            _write_demo(src, data[name], name, n, reads, plan, writer, finite)
            writer.end_episode()
            bar.update(n)
    writer.set_meta(schema.EPISODE_NAME, np.array(plan.demos))
    writer.set_meta(schema.EPISODE_INSTRUCTION, np.array(plan.instructions))
    for key, indices in plan.filters.items():
        writer.set_meta(f"{schema.FILTER_PREFIX}{key}", np.asarray(indices, dtype=np.int64))


def _write_demo(
    src: Path,
    demo: h5py.Group,
    name: str,
    n: int,
    reads: dict[str, Read],
    plan: Plan,
    writer: StoreWriter,
    finite: NonFinite,
) -> None:
    def check(label: str) -> Callable[[np.ndarray, int], None]:
        def run(rows: np.ndarray, start: int) -> None:
            finite.check(label, rows, lambda row: f"{src}: {name} step {start + row}")

        return run

    with h5.reading(src, name):
        obs = demo["obs"]
        for key in plan.cameras:
            ds = obs[plan.path(key)]
            _copy(writer, key, ds, n, np.dtype(np.uint8), reads[key], _no_check)
        for key in plan.lowdim + plan.maps:
            dtype, path = plan.shapes[key][1], plan.path(key)
            _copy(writer, key, obs[path], n, dtype, reads[key], check(f"obs/{path}"))
        actions = demo["actions"]
        f32 = np.dtype(np.float32)
        _copy(writer, "action", actions, n, f32, reads["action"], check("actions"))


def _copy(
    writer: StoreWriter,
    name: str,
    ds: h5py.Dataset,
    n: int,
    dtype: np.dtype,
    read: Read,
    check: Callable[[np.ndarray, int], None],
) -> None:
    """Stream one dataset into the store: HDF5 reads (and casts) straight into shard buffers;
    `check(rows, first_step)` sees every block as it will be stored."""
    direct, block = read
    if direct:

        def read_into(dest: np.ndarray, start: int, stop: int) -> None:
            ds.read_direct(dest, np.s_[start:stop])
            check(dest, start)

        writer.fill(name, n, read_into)
        return
    for start in range(0, n, block):
        with np.errstate(over="ignore"):  # beyond float32's range: inf, which `check` reports
            rows = np.asarray(ds[start : start + block], dtype=dtype)
        check(rows, start)
        writer.append(name, rows)
