"""Importers: one per source kind, each the only user of its format's library.

Every importer module has the same entry point, `import_source(cfg, out, *, inputs, force,
progress) -> report`: the source's config section (validated by `pipeline.config`), its inputs
(default: `cfg.path`), the output store. `import_source` here picks the module by `cfg.kind`,
so the `s2 import` commands and the `import@<source>` stage run the same code.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

from pipeline.config import SourceConfig

IMPORTERS = {"hdf5": "pipeline.sources.hdf5", "bags": "pipeline.sources.rosbag"}


class ImportReport(Protocol):
    @property
    def frames(self) -> int: ...

    def summary(self) -> str: ...


def import_source(
    cfg: SourceConfig,
    out: Path,
    *,
    inputs: Sequence[Path] | None = None,
    force: bool = False,
    progress: bool = False,
) -> ImportReport:
    """Import one source into an imported store at `out`, with the importer of its kind."""
    module = importlib.import_module(IMPORTERS[cfg.kind])  # lazy: h5py / rosbags load on use
    report: ImportReport = module.import_source(
        cfg, out, inputs=inputs, force=force, progress=progress
    )
    return report
