"""DVC stage depth@<source>: Depth-Anything-V2 over every frame -> a depth store.

    python stages/depth.py SOURCE --imported data/imported/SOURCE.zarr \
        --out data/features/SOURCE/depth.zarr

Reads `depth.*`, the depth model (`models.depth`, `models.dir`) and `ray.*`; runs on Ray, as
`s2 depth` does. Errors are one line on stderr, exit status 2 (pipeline/stages/runner.py).
"""

import sys

from pipeline.process import prepare_process

prepare_process()  # OpenMP reads its settings once, when torch starts: before it does

from pipeline.stages.depth import STAGE  # noqa: E402
from pipeline.stages.runner import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(STAGE, doc=__doc__))
