"""DVC stage assemble@<variant>: imported + depth + mask -> data/datasets/<variant>.zarr.

    python stages/assemble.py VARIANT --imported data/imported/SOURCE.zarr \
        --depth data/features/SOURCE/depth.zarr --mask data/features/VARIANT/mask.zarr \
        --out data/datasets/VARIANT.zarr

Reads `variants.<VARIANT>`; as `s2 assemble` does. Errors are one line on stderr, exit status
2 (pipeline/stages/runner.py).
"""

import sys

from pipeline.stages.assemble import STAGE
from pipeline.stages.runner import main

if __name__ == "__main__":
    sys.exit(main(STAGE, doc=__doc__))
