# The category-transfer benchmark as DVC stages. This folder is a DVC project of its own
# (`dvc init --subdir`), so the repository's pipeline never sees these stages: `dvc repro`,
# `dvc status` and `dvc metrics show` at the root stay about your data. From this folder:
#   dvc repro transfer@ground_truth     # this CPU: about 15 minutes
#   dvc repro transfer@models           # needs the real weights in ../../weights
#   dvc metrics show
# The work folder (data, policies) stays outside DVC's cache; the metrics are the output.
# The code deps are written by `scripts/stage_deps.py --write` (tests/test_stage_deps.py).
stages:
  transfer:
    foreach: [ground_truth, models]
    do:
      cmd: >-
        python ../transfer.py --features ${item} --models-dir ../../weights
        --workdir ../../data/benchmarks/transfer-${item} --out metrics/transfer-${item}.json
      deps:
        - ../../pipeline/__init__.py
        - ../../pipeline/config.py
        - ../../pipeline/derived/__init__.py
        - ../../pipeline/derived/assemble.py
        - ../../pipeline/derived/chain.py
        - ../../pipeline/derived/common.py
        - ../../pipeline/derived/depth.py
        - ../../pipeline/derived/ground_truth.py
        - ../../pipeline/derived/segment.py
        - ../../pipeline/derived/tasks.py
        - ../../pipeline/distributed.py
        - ../../pipeline/errors.py
        - ../../pipeline/features.py
        - ../../pipeline/ground_truth.py
        - ../../pipeline/interrupts.py
        - ../../pipeline/models/__init__.py
        - ../../pipeline/models/depth.py
        - ../../pipeline/models/grounded_sam2.py
        - ../../pipeline/models/loading.py
        - ../../pipeline/outputs.py
        - ../../pipeline/params_yaml.py
        - ../../pipeline/samples/__init__.py
        - ../../pipeline/samples/hdf5.py
        - ../../pipeline/samples/instances.py
        - ../../pipeline/samples/render.py
        - ../../pipeline/samples/scene.py
        - ../../pipeline/schema.py
        - ../../pipeline/sources/__init__.py
        - ../../pipeline/sources/bag_files.py
        - ../../pipeline/sources/digest.py
        - ../../pipeline/sources/hdf5.py
        - ../../pipeline/sources/hdf5_access.py
        - ../../pipeline/sources/nonfinite.py
        - ../../pipeline/sources/resample.py
        - ../../pipeline/sources/rosbag.py
        - ../../pipeline/stats.py
        - ../../pipeline/storage.py
        - ../../pipeline/store.py
        - ../../pipeline/store_checks.py
        - ../../s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - ../../trainer/__init__.py
        - ../../trainer/checkpoint.py
        - ../../trainer/data.py
        - ../../trainer/evaluate.py
        - ../../trainer/model.py
        - ../../trainer/policy.py
        - ../../trainer/sim.py
        - ../../trainer/train.py
        - ../transfer.py
      metrics:
        - metrics/transfer-${item}.json:
            cache: false
