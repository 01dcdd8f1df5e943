"""DVC stage train@<experiment>: an S²-Diffusion policy (or a baseline) -> models/<experiment>/.

    python stages/train.py EXPERIMENT --dataset data/datasets/VARIANT.zarr \
        --metrics metrics/EXPERIMENT/train.json --plot metrics/EXPERIMENT/train_loss.csv \
        --out models/EXPERIMENT

Reads `experiments.<EXPERIMENT>.variant` and `.train`; `[rgb]` experiments read the camera of
the imported store the dataset was built from. Writes `checkpoint.pt` into --out, the run's
summary to --metrics and the loss log to --plot. Errors are one line on stderr, exit status 2
(pipeline/stages/runner.py).
"""

import sys

from pipeline.process import prepare_process

prepare_process()  # OpenMP reads its settings once, when torch starts: before it does

from pipeline.stages.runner import main  # noqa: E402
from trainer.stages.train import TRAIN_STAGE  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(TRAIN_STAGE, doc=__doc__))
