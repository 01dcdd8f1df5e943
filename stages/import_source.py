"""DVC stage import@<source>: one source of params.yaml -> data/imported/<source>.zarr.

    python stages/import_source.py SOURCE --out data/imported/SOURCE.zarr

Reads `sources.<SOURCE>` and runs the importer of its kind (HDF5 file or bags), exactly as
`s2 import` does. Errors are one line on stderr, exit status 2 (pipeline/stages/runner.py).
"""

import sys

from pipeline.process import prepare_process

prepare_process()  # OpenMP reads its settings once, when torch starts: before it does

from pipeline.stages.importing import STAGE  # noqa: E402
from pipeline.stages.runner import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(STAGE, doc=__doc__))
