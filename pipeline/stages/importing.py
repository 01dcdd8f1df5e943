"""import@<source>: one recording (an HDF5 file, a bag or a folder of bags) -> an imported store.

The importer of the source's kind (`pipeline.sources.import_source`), with the source's section
of params.yaml, exactly as `s2 import hdf5` / `s2 import bags` run it.
"""

from __future__ import annotations

from pipeline import config
from pipeline.sources import import_source
from pipeline.stages.runner import Stage

STAGE = Stage("import", "source", config.source_stage, import_source, script="import_source")
