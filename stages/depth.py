"""DVC stage depth@<source>: Depth-Anything-V2 over every frame -> a depth store.

    python stages/depth.py SOURCE --imported data/imported/SOURCE.zarr \
        --out data/features/SOURCE/depth.zarr

Reads `depth.*`, the depth model (`models.depth`, `models.dir`) and `ray.*`; runs on Ray, as
`s2 depth` does. Errors are one line on stderr, exit status 2 (pipeline/run_stage.py).
"""

import sys

from pipeline.run_stage import main

if __name__ == "__main__":
    sys.exit(main("depth", doc=__doc__))
