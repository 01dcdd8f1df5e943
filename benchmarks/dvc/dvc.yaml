# The category-transfer benchmark as DVC stages. This folder is a DVC project of its own
# (`dvc init --subdir`), so the repository's pipeline never sees these stages: `dvc repro`,
# `dvc status` and `dvc metrics show` at the root stay about your data. From this folder:
#   dvc repro transfer@ground_truth     # this CPU: about 15 minutes
#   dvc repro transfer@models           # needs the real weights in ../../weights
#   dvc metrics show
# The work folder (data, policies) stays outside DVC's cache; the metrics are the output.
stages:
  transfer:
    foreach: [ground_truth, models]
    do:
      cmd: >-
        python ../transfer.py --features ${item} --models-dir ../../weights
        --workdir ../../data/benchmarks/transfer-${item} --out metrics/transfer-${item}.json
      deps:
        - ../transfer.py
        - ../../pipeline
        - ../../trainer
      metrics:
        - metrics/transfer-${item}.json:
            cache: false
