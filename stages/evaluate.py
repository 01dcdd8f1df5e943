"""DVC stage evaluate@<experiment>: offline action error of a policy -> metrics and plots.

    python stages/evaluate.py EXPERIMENT --model models/EXPERIMENT --datasets data/datasets \
        --plots metrics/EXPERIMENT/eval_by_step --out metrics/EXPERIMENT/eval.json

Reads `experiments.<EXPERIMENT>.eval` (eval_on, inference_steps, eval_windows); evaluates on
the training variant's held-out episodes and on every episode of each `eval_on` variant.
Errors are one line on stderr, exit status 2 (pipeline/stages/runner.py).
"""

import sys

from pipeline.process import prepare_process

prepare_process()  # OpenMP reads its settings once, when torch starts: before it does

from pipeline.stages.runner import main  # noqa: E402
from trainer.stages.evaluate import EVALUATE_STAGE  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(EVALUATE_STAGE, doc=__doc__))
