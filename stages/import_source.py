"""DVC stage import@<source>: one source of params.yaml -> data/imported/<source>.zarr.

    python stages/import_source.py SOURCE --out data/imported/SOURCE.zarr

Reads `sources.<SOURCE>` and runs the importer of its kind (HDF5 file or bags), exactly as
`s2 import` does. Errors are one line on stderr, exit status 2 (pipeline/run_stage.py).
"""

import sys

from pipeline.run_stage import main

if __name__ == "__main__":
    sys.exit(main("import", doc=__doc__))
