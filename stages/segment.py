"""DVC stage segment@<variant>: Grounded-SAM2 with the variant's prompt -> a mask store.

    python stages/segment.py VARIANT --imported data/imported/SOURCE.zarr \
        --out data/features/VARIANT/mask.zarr

Reads `variants.<VARIANT>`, `segment.*`, the detector and segmenter models and `ray.*`; runs on
Ray, as `s2 segment` does. Errors are one line on stderr, exit status 2 (pipeline/stages/runner.py).
"""

import sys

from pipeline.process import prepare_process

prepare_process()  # OpenMP reads its settings once, when torch starts: before it does

from pipeline.stages.runner import main  # noqa: E402
from pipeline.stages.segment import STAGE  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(STAGE, doc=__doc__))
