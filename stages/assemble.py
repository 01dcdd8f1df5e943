"""DVC stage assemble@<variant>: imported + depth + mask -> data/datasets/<variant>.zarr.

    python stages/assemble.py VARIANT --imported data/imported/SOURCE.zarr \
        --depth data/features/SOURCE/depth.zarr --mask data/features/VARIANT/mask.zarr \
        --out data/datasets/VARIANT.zarr

Reads `variants.<VARIANT>`; as `s2 assemble` does. Errors are one line on stderr, exit status
2 (pipeline/stages/runner.py).
"""

import sys

from pipeline.process import prepare_process

prepare_process()  # OpenMP reads its settings once, when torch starts: before it does

from pipeline.stages.assemble import STAGE  # noqa: E402
from pipeline.stages.runner import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(STAGE, doc=__doc__))
