"""DVC stage export@<name>: data/datasets/<variant>.zarr -> data/exports/<name>.

    python stages/export.py NAME --dataset data/datasets/VARIANT.zarr --out data/exports/NAME

Reads `exports.<NAME>` (variant, to, rgb); as `s2 export` does (docs/formats.md). Errors are
one line on stderr, exit status 2 (pipeline/stages/runner.py).
"""

import sys

from pipeline.process import prepare_process

prepare_process()  # as every stage script: before anything could start torch

from pipeline.stages.export import STAGE  # noqa: E402
from pipeline.stages.runner import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(STAGE, doc=__doc__))
