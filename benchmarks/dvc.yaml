# The category-transfer benchmark as DVC stages, apart from the main graph so that `dvc repro`
# at the root never starts a 30-minute run:
#   dvc repro benchmarks/dvc.yaml:transfer@ground_truth    (this CPU: about 30 minutes)
#   dvc repro benchmarks/dvc.yaml:transfer@models          (needs the real weights in weights/)
#   dvc metrics show benchmarks/metrics/transfer-ground_truth.json
# The work folder (data, policies) stays outside DVC's cache; the metrics are the output.
stages:
  transfer:
    foreach: [ground_truth, models]
    do:
      cmd: >-
        python transfer.py --features ${item} --models-dir ../weights
        --workdir ../data/benchmarks/transfer-${item} --out metrics/transfer-${item}.json
      deps:
        - transfer.py
        - ../pipeline
        - ../trainer
      metrics:
        - metrics/transfer-${item}.json:
            cache: false
