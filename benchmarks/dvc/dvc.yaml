# The category-transfer benchmark as DVC stages. This folder is a DVC project of its own
# (`dvc init --subdir`), so the repository's pipeline never sees these stages: `dvc repro`,
# `dvc status` and `dvc metrics show` at the root stay about your data. From this folder:
#   dvc repro transfer@ground_truth     # this CPU: about 15 minutes
#   dvc repro transfer@models           # needs the real weights in ../../weights
#   dvc repro transfer-robosuite        # robosuite Lift; needs ../../scripts/robosuite_env.sh first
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
        - ../../pipeline/config/__init__.py
        - ../../pipeline/config/experiments.py
        - ../../pipeline/config/parse.py
        - ../../pipeline/config/sections.py
        - ../../pipeline/config/stages.py
        - ../../pipeline/config/yaml_file.py
        - ../../pipeline/errors.py
        - ../../pipeline/execution/__init__.py
        - ../../pipeline/execution/executors.py
        - ../../pipeline/execution/ray_executor.py
        - ../../pipeline/execution/resources.py
        - ../../pipeline/execution/threads.py
        - ../../pipeline/execution/work.py
        - ../../pipeline/features/__init__.py
        - ../../pipeline/features/channels.py
        - ../../pipeline/features/encoder.py
        - ../../pipeline/features/ground_truth.py
        - ../../pipeline/features/models/__init__.py
        - ../../pipeline/features/models/depth.py
        - ../../pipeline/features/models/grounded_sam2.py
        - ../../pipeline/features/models/loading.py
        - ../../pipeline/features/models/sam2_video.py
        - ../../pipeline/features/tracking.py
        - ../../pipeline/interrupts.py
        - ../../pipeline/process.py
        - ../../pipeline/prompt.py
        - ../../pipeline/samples/__init__.py
        - ../../pipeline/samples/hdf5.py
        - ../../pipeline/samples/instances.py
        - ../../pipeline/samples/render.py
        - ../../pipeline/samples/scene.py
        - ../../pipeline/schema.py
        - ../../pipeline/sources/__init__.py
        - ../../pipeline/sources/bags/__init__.py
        - ../../pipeline/sources/bags/clocks.py
        - ../../pipeline/sources/bags/episode.py
        - ../../pipeline/sources/bags/fields.py
        - ../../pipeline/sources/bags/files.py
        - ../../pipeline/sources/bags/frames.py
        - ../../pipeline/sources/bags/images.py
        - ../../pipeline/sources/bags/importer.py
        - ../../pipeline/sources/bags/info.py
        - ../../pipeline/sources/bags/reading.py
        - ../../pipeline/sources/bags/resample.py
        - ../../pipeline/sources/bags/streams.py
        - ../../pipeline/sources/digest.py
        - ../../pipeline/sources/filetype.py
        - ../../pipeline/sources/hdf5/__init__.py
        - ../../pipeline/sources/hdf5/access.py
        - ../../pipeline/sources/hdf5/importer.py
        - ../../pipeline/sources/hdf5/layout.py
        - ../../pipeline/sources/hdf5/plan.py
        - ../../pipeline/sources/lerobot/__init__.py
        - ../../pipeline/sources/lerobot/importer.py
        - ../../pipeline/sources/lerobot/layout.py
        - ../../pipeline/sources/lerobot/reading.py
        - ../../pipeline/sources/nonfinite.py
        - ../../pipeline/stages/__init__.py
        - ../../pipeline/stages/assemble.py
        - ../../pipeline/stages/cache.py
        - ../../pipeline/stages/chain.py
        - ../../pipeline/stages/common.py
        - ../../pipeline/stages/depth.py
        - ../../pipeline/stages/ground_truth.py
        - ../../pipeline/stages/report.py
        - ../../pipeline/stages/runner.py
        - ../../pipeline/stages/segment.py
        - ../../pipeline/stages/tasks.py
        - ../../pipeline/store/__init__.py
        - ../../pipeline/store/cache.py
        - ../../pipeline/store/codecs.py
        - ../../pipeline/store/digests.py
        - ../../pipeline/store/identity.py
        - ../../pipeline/store/leftovers.py
        - ../../pipeline/store/locks.py
        - ../../pipeline/store/manifest.py
        - ../../pipeline/store/outputs.py
        - ../../pipeline/store/reader.py
        - ../../pipeline/store/stats.py
        - ../../pipeline/store/writer.py
        - ../../s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - ../../trainer/__init__.py
        - ../../trainer/checkpoint.py
        - ../../trainer/data.py
        - ../../trainer/episodes.py
        - ../../trainer/evaluate.py
        - ../../trainer/model.py
        - ../../trainer/normalize.py
        - ../../trainer/policy.py
        - ../../trainer/sim.py
        - ../../trainer/train.py
        - ../../trainer/windows.py
        - ../transfer.py
      metrics:
        - metrics/transfer-${item}.json:
            cache: false
  # The same benchmark in robosuite's Lift (benchmarks/robosuite_transfer.py); needs
  # .venv-robosuite (scripts/robosuite_env.sh). Its own stage, not a third `transfer` item: the
  # two scripts differ, and a stage's script must be spelt out for its code deps to be computed.
  transfer-robosuite:
    cmd: >-
      python ../robosuite_transfer.py --workdir ../../data/benchmarks/transfer-robosuite
      --out metrics/transfer-robosuite.json
    deps:
      - ../../scripts/robosuite-constraints.txt
      - ../../pipeline/__init__.py
      - ../../pipeline/config/__init__.py
      - ../../pipeline/config/experiments.py
      - ../../pipeline/config/parse.py
      - ../../pipeline/config/sections.py
      - ../../pipeline/config/stages.py
      - ../../pipeline/config/yaml_file.py
      - ../../pipeline/errors.py
      - ../../pipeline/execution/__init__.py
      - ../../pipeline/execution/executors.py
      - ../../pipeline/execution/ray_executor.py
      - ../../pipeline/execution/resources.py
      - ../../pipeline/execution/threads.py
      - ../../pipeline/execution/work.py
      - ../../pipeline/features/__init__.py
      - ../../pipeline/features/channels.py
      - ../../pipeline/features/encoder.py
      - ../../pipeline/features/ground_truth.py
      - ../../pipeline/features/models/__init__.py
      - ../../pipeline/features/models/depth.py
      - ../../pipeline/features/models/grounded_sam2.py
      - ../../pipeline/features/models/loading.py
      - ../../pipeline/features/models/sam2_video.py
      - ../../pipeline/features/tracking.py
      - ../../pipeline/interrupts.py
      - ../../pipeline/process.py
      - ../../pipeline/prompt.py
      - ../../pipeline/samples/__init__.py
      - ../../pipeline/samples/hdf5.py
      - ../../pipeline/samples/instances.py
      - ../../pipeline/samples/render.py
      - ../../pipeline/samples/scene.py
      - ../../pipeline/schema.py
      - ../../pipeline/sources/__init__.py
      - ../../pipeline/sources/bags/__init__.py
      - ../../pipeline/sources/bags/clocks.py
      - ../../pipeline/sources/bags/episode.py
      - ../../pipeline/sources/bags/fields.py
      - ../../pipeline/sources/bags/files.py
      - ../../pipeline/sources/bags/frames.py
      - ../../pipeline/sources/bags/images.py
      - ../../pipeline/sources/bags/importer.py
      - ../../pipeline/sources/bags/info.py
      - ../../pipeline/sources/bags/reading.py
      - ../../pipeline/sources/bags/resample.py
      - ../../pipeline/sources/bags/streams.py
      - ../../pipeline/sources/digest.py
      - ../../pipeline/sources/filetype.py
      - ../../pipeline/sources/hdf5/__init__.py
      - ../../pipeline/sources/hdf5/access.py
      - ../../pipeline/sources/hdf5/importer.py
      - ../../pipeline/sources/hdf5/layout.py
      - ../../pipeline/sources/hdf5/plan.py
      - ../../pipeline/sources/lerobot/__init__.py
      - ../../pipeline/sources/lerobot/importer.py
      - ../../pipeline/sources/lerobot/layout.py
      - ../../pipeline/sources/lerobot/reading.py
      - ../../pipeline/sources/nonfinite.py
      - ../../pipeline/stages/__init__.py
      - ../../pipeline/stages/assemble.py
      - ../../pipeline/stages/cache.py
      - ../../pipeline/stages/chain.py
      - ../../pipeline/stages/common.py
      - ../../pipeline/stages/depth.py
      - ../../pipeline/stages/ground_truth.py
      - ../../pipeline/stages/report.py
      - ../../pipeline/stages/runner.py
      - ../../pipeline/stages/segment.py
      - ../../pipeline/stages/tasks.py
      - ../../pipeline/store/__init__.py
      - ../../pipeline/store/cache.py
      - ../../pipeline/store/codecs.py
      - ../../pipeline/store/digests.py
      - ../../pipeline/store/identity.py
      - ../../pipeline/store/leftovers.py
      - ../../pipeline/store/locks.py
      - ../../pipeline/store/manifest.py
      - ../../pipeline/store/outputs.py
      - ../../pipeline/store/reader.py
      - ../../pipeline/store/stats.py
      - ../../pipeline/store/writer.py
      - ../../s2-zarr-codecs/s2_zarr_codecs/__init__.py
      - ../../trainer/__init__.py
      - ../../trainer/checkpoint.py
      - ../../trainer/data.py
      - ../../trainer/episodes.py
      - ../../trainer/evaluate.py
      - ../../trainer/model.py
      - ../../trainer/normalize.py
      - ../../trainer/policy.py
      - ../../trainer/sim.py
      - ../../trainer/train.py
      - ../../trainer/windows.py
      - ../robosuite_lift/client.py
      - ../robosuite_lift/protocol.py
      - ../robosuite_lift/sim.py
      - ../robosuite_transfer.py
      - ../transfer.py
    metrics:
      - metrics/transfer-robosuite.json:
          cache: false
