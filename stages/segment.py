"""DVC stage segment@<variant>: Grounded-SAM2 with the variant's prompt -> a mask store.

    python stages/segment.py VARIANT --imported data/imported/SOURCE.zarr \
        --out data/features/VARIANT/mask.zarr

Reads `variants.<VARIANT>`, `segment.*`, the detector and segmenter models and `ray.*`; runs on
Ray, as `s2 segment` does. Errors are one line on stderr, exit status 2 (pipeline/stages/runner.py).
"""

import sys

from pipeline.stages.runner import main
from pipeline.stages.segment import STAGE

if __name__ == "__main__":
    sys.exit(main(STAGE, doc=__doc__))
