"""Importers: one package per source kind, each the only user of its format's library.

Every importer has the same shape, `import_<kind>(cfg, out, *, inputs, force, progress) ->
report`: the source's config section (validated by `pipeline.config`), its inputs (default:
`cfg.path`), the output store (`pipeline.sources.hdf5.import_hdf5`,
`pipeline.sources.bags.import_bags`). `import_source` here picks the importer by `cfg.kind`,
so the `s2 import` commands and the `import@<source>` stage run the same code.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

from pipeline.config import SourceConfig

# kind -> (package, function); imported on use, so h5py / rosbags load only when needed
IMPORTERS = {
    "hdf5": ("pipeline.sources.hdf5", "import_hdf5"),
    "bags": ("pipeline.sources.bags", "import_bags"),
    "lerobot": ("pipeline.sources.lerobot", "import_lerobot"),
}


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
    package, name = IMPORTERS[cfg.kind]
    importer = getattr(importlib.import_module(package), name)
    report: ImportReport = importer(cfg, out, inputs=inputs, force=force, progress=progress)
    return report
