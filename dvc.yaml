# The stage graph (see DESIGN.md). Every path lives here; each stage lists only the params keys
# it reads, so DVC re-runs exactly the stages a params change affects: a new prompt re-runs
# segment@ and assemble@ of its variant, a depth setting every depth@ and assemble@, and `ray.*`
# (where the models run, not what they compute) nothing. Model folders (`models.dir`) are deps,
# so replacing the weights re-runs the stages that use them.
stages:
  # params.yaml checked as a whole before any other stage (stages/check.py): its dep is the
  # whole file, so any edit runs it and a misspelt section or key stops `dvc repro` with one
  # line; its output (committed, never changing while the params are valid) is every other
  # stage's first dep, so a valid edit re-runs only this and the stages that read the keys.
  check:
    cmd: python stages/check.py --out params.checked
    deps:
      - params.yaml
      - pipeline/__init__.py
      - pipeline/config/__init__.py
      - pipeline/config/experiments.py
      - pipeline/config/parse.py
      - pipeline/config/sections.py
      - pipeline/config/stages.py
      - pipeline/config/yaml_file.py
      - pipeline/errors.py
      - pipeline/interrupts.py
      - pipeline/prompt.py
      - stages/check.py
    outs:
      - params.checked:
          cache: false
          persist: true

  import:
    foreach: ${sources}
    do:
      cmd: python stages/import_source.py ${key} --out data/imported/${key}.zarr
      deps:
        - params.checked
        - ${item.path}
        - pipeline/__init__.py
        - pipeline/config/__init__.py
        - pipeline/config/experiments.py
        - pipeline/config/parse.py
        - pipeline/config/sections.py
        - pipeline/config/stages.py
        - pipeline/config/yaml_file.py
        - pipeline/errors.py
        - pipeline/interrupts.py
        - pipeline/process.py
        - pipeline/prompt.py
        - pipeline/schema.py
        - pipeline/sources/__init__.py
        - pipeline/sources/bags/__init__.py
        - pipeline/sources/bags/clocks.py
        - pipeline/sources/bags/episode.py
        - pipeline/sources/bags/fields.py
        - pipeline/sources/bags/files.py
        - pipeline/sources/bags/frames.py
        - pipeline/sources/bags/images.py
        - pipeline/sources/bags/importer.py
        - pipeline/sources/bags/info.py
        - pipeline/sources/bags/reading.py
        - pipeline/sources/bags/resample.py
        - pipeline/sources/bags/streams.py
        - pipeline/sources/digest.py
        - pipeline/sources/filetype.py
        - pipeline/sources/hdf5/__init__.py
        - pipeline/sources/hdf5/access.py
        - pipeline/sources/hdf5/importer.py
        - pipeline/sources/hdf5/layout.py
        - pipeline/sources/hdf5/plan.py
        - pipeline/sources/lerobot/__init__.py
        - pipeline/sources/lerobot/importer.py
        - pipeline/sources/lerobot/layout.py
        - pipeline/sources/lerobot/reading.py
        - pipeline/sources/nonfinite.py
        - pipeline/stages/__init__.py
        - pipeline/stages/importing.py
        - pipeline/stages/report.py
        - pipeline/stages/runner.py
        - pipeline/store/__init__.py
        - pipeline/store/codecs.py
        - pipeline/store/digests.py
        - pipeline/store/identity.py
        - pipeline/store/leftovers.py
        - pipeline/store/locks.py
        - pipeline/store/manifest.py
        - pipeline/store/outputs.py
        - pipeline/store/reader.py
        - pipeline/store/writer.py
        - s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - stages/import_source.py
      params:
        - sources.${key}
      outs:
        - data/imported/${key}.zarr

  depth:
    foreach: ${sources}
    do:
      cmd: >-
        python stages/depth.py ${key} --imported data/imported/${key}.zarr
        --out data/features/${key}/depth.zarr
      deps:
        - params.checked
        - data/imported/${key}.zarr
        - ${models.dir}/depth
        - pipeline/__init__.py
        - pipeline/config/__init__.py
        - pipeline/config/experiments.py
        - pipeline/config/parse.py
        - pipeline/config/sections.py
        - pipeline/config/stages.py
        - pipeline/config/yaml_file.py
        - pipeline/errors.py
        - pipeline/execution/__init__.py
        - pipeline/execution/executors.py
        - pipeline/execution/ray_executor.py
        - pipeline/execution/resources.py
        - pipeline/execution/threads.py
        - pipeline/execution/work.py
        - pipeline/features/__init__.py
        - pipeline/features/channels.py
        - pipeline/features/encoder.py
        - pipeline/features/ground_truth.py
        - pipeline/features/models/__init__.py
        - pipeline/features/models/depth.py
        - pipeline/features/models/grounded_sam2.py
        - pipeline/features/models/loading.py
        - pipeline/features/models/sam2_video.py
        - pipeline/features/tracking.py
        - pipeline/interrupts.py
        - pipeline/process.py
        - pipeline/prompt.py
        - pipeline/schema.py
        - pipeline/stages/__init__.py
        - pipeline/stages/cache.py
        - pipeline/stages/common.py
        - pipeline/stages/depth.py
        - pipeline/stages/ground_truth.py
        - pipeline/stages/report.py
        - pipeline/stages/runner.py
        - pipeline/stages/tasks.py
        - pipeline/store/__init__.py
        - pipeline/store/cache.py
        - pipeline/store/codecs.py
        - pipeline/store/digests.py
        - pipeline/store/identity.py
        - pipeline/store/leftovers.py
        - pipeline/store/locks.py
        - pipeline/store/manifest.py
        - pipeline/store/outputs.py
        - pipeline/store/reader.py
        - pipeline/store/writer.py
        - s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - stages/depth.py
      params:
        - depth
        - models.depth
        - models.dir
      outs:
        - data/features/${key}/depth.zarr

  segment:
    foreach: ${variants}
    do:
      cmd: >-
        python stages/segment.py ${key} --imported data/imported/${item.source}.zarr
        --out data/features/${key}/mask.zarr
      deps:
        - params.checked
        - data/imported/${item.source}.zarr
        - ${models.dir}/detector
        - ${models.dir}/segmenter
        - pipeline/__init__.py
        - pipeline/config/__init__.py
        - pipeline/config/experiments.py
        - pipeline/config/parse.py
        - pipeline/config/sections.py
        - pipeline/config/stages.py
        - pipeline/config/yaml_file.py
        - pipeline/errors.py
        - pipeline/execution/__init__.py
        - pipeline/execution/executors.py
        - pipeline/execution/ray_executor.py
        - pipeline/execution/resources.py
        - pipeline/execution/threads.py
        - pipeline/execution/work.py
        - pipeline/features/__init__.py
        - pipeline/features/channels.py
        - pipeline/features/encoder.py
        - pipeline/features/ground_truth.py
        - pipeline/features/models/__init__.py
        - pipeline/features/models/depth.py
        - pipeline/features/models/grounded_sam2.py
        - pipeline/features/models/loading.py
        - pipeline/features/models/sam2_video.py
        - pipeline/features/tracking.py
        - pipeline/interrupts.py
        - pipeline/process.py
        - pipeline/prompt.py
        - pipeline/schema.py
        - pipeline/stages/__init__.py
        - pipeline/stages/cache.py
        - pipeline/stages/common.py
        - pipeline/stages/ground_truth.py
        - pipeline/stages/report.py
        - pipeline/stages/runner.py
        - pipeline/stages/segment.py
        - pipeline/stages/tasks.py
        - pipeline/store/__init__.py
        - pipeline/store/cache.py
        - pipeline/store/codecs.py
        - pipeline/store/digests.py
        - pipeline/store/identity.py
        - pipeline/store/leftovers.py
        - pipeline/store/locks.py
        - pipeline/store/manifest.py
        - pipeline/store/outputs.py
        - pipeline/store/reader.py
        - pipeline/store/writer.py
        - s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - stages/segment.py
      params:
        - variants.${key}
        - segment
        - models.detector
        - models.segmenter
        - models.dir
      outs:
        - data/features/${key}/mask.zarr

  assemble:
    foreach: ${variants}
    do:
      cmd: >-
        python stages/assemble.py ${key} --imported data/imported/${item.source}.zarr
        --depth data/features/${item.source}/depth.zarr --mask data/features/${key}/mask.zarr
        --out data/datasets/${key}.zarr
      deps:
        - params.checked
        - data/imported/${item.source}.zarr
        - data/features/${item.source}/depth.zarr
        - data/features/${key}/mask.zarr
        - pipeline/__init__.py
        - pipeline/config/__init__.py
        - pipeline/config/experiments.py
        - pipeline/config/parse.py
        - pipeline/config/sections.py
        - pipeline/config/stages.py
        - pipeline/config/yaml_file.py
        - pipeline/errors.py
        - pipeline/features/__init__.py
        - pipeline/features/channels.py
        - pipeline/interrupts.py
        - pipeline/process.py
        - pipeline/prompt.py
        - pipeline/schema.py
        - pipeline/stages/__init__.py
        - pipeline/stages/assemble.py
        - pipeline/stages/report.py
        - pipeline/stages/runner.py
        - pipeline/store/__init__.py
        - pipeline/store/codecs.py
        - pipeline/store/digests.py
        - pipeline/store/identity.py
        - pipeline/store/leftovers.py
        - pipeline/store/locks.py
        - pipeline/store/manifest.py
        - pipeline/store/outputs.py
        - pipeline/store/reader.py
        - pipeline/store/stats.py
        - pipeline/store/writer.py
        - s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - stages/assemble.py
      params:
        - variants.${key}
      outs:
        - data/datasets/${key}.zarr

  # An assembled dataset in another trainer's layout (docs/formats.md), one per `exports` entry
  # (none by default): data/exports/<name> is a zarr-2 replay buffer, a robomimic HDF5 file or
  # a LeRobot folder, as `to` says.
  export:
    foreach: ${exports}
    do:
      cmd: >-
        python stages/export.py ${key} --dataset data/datasets/${item.variant}.zarr
        --out data/exports/${key}
      deps:
        - params.checked
        - data/datasets/${item.variant}.zarr
        - pipeline/__init__.py
        - pipeline/config/__init__.py
        - pipeline/config/experiments.py
        - pipeline/config/parse.py
        - pipeline/config/sections.py
        - pipeline/config/stages.py
        - pipeline/config/yaml_file.py
        - pipeline/errors.py
        - pipeline/exports/__init__.py
        - pipeline/exports/common.py
        - pipeline/exports/diffusion_policy.py
        - pipeline/exports/lerobot.py
        - pipeline/exports/lerobot_stats.py
        - pipeline/exports/robomimic.py
        - pipeline/interrupts.py
        - pipeline/process.py
        - pipeline/prompt.py
        - pipeline/schema.py
        - pipeline/sources/__init__.py
        - pipeline/sources/bags/__init__.py
        - pipeline/sources/bags/clocks.py
        - pipeline/sources/bags/episode.py
        - pipeline/sources/bags/fields.py
        - pipeline/sources/bags/files.py
        - pipeline/sources/bags/frames.py
        - pipeline/sources/bags/images.py
        - pipeline/sources/bags/importer.py
        - pipeline/sources/bags/info.py
        - pipeline/sources/bags/reading.py
        - pipeline/sources/bags/resample.py
        - pipeline/sources/bags/streams.py
        - pipeline/sources/digest.py
        - pipeline/sources/filetype.py
        - pipeline/sources/hdf5/__init__.py
        - pipeline/sources/hdf5/access.py
        - pipeline/sources/hdf5/importer.py
        - pipeline/sources/hdf5/layout.py
        - pipeline/sources/hdf5/plan.py
        - pipeline/sources/lerobot/__init__.py
        - pipeline/sources/lerobot/importer.py
        - pipeline/sources/lerobot/layout.py
        - pipeline/sources/lerobot/reading.py
        - pipeline/sources/nonfinite.py
        - pipeline/stages/__init__.py
        - pipeline/stages/export.py
        - pipeline/stages/report.py
        - pipeline/stages/runner.py
        - pipeline/store/__init__.py
        - pipeline/store/codecs.py
        - pipeline/store/digests.py
        - pipeline/store/identity.py
        - pipeline/store/leftovers.py
        - pipeline/store/locks.py
        - pipeline/store/manifest.py
        - pipeline/store/outputs.py
        - pipeline/store/reader.py
        - pipeline/store/writer.py
        - s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - stages/export.py
      params:
        - exports.${key}
      outs:
        - data/exports/${key}

  # An experiment trains on its variant's dataset. `[rgb]` experiments read the camera of the
  # imported store that dataset was built from (checked to be it); DVC cannot name that store
  # per experiment (no lookup of variants.<variant>.source), so the dataset stands for it.
  # Only the variant and the `train` dict are listed: editing `eval` never retrains.
  train:
    foreach: ${experiments}
    do:
      cmd: >-
        python stages/train.py ${key} --dataset data/datasets/${item.variant}.zarr
        --metrics metrics/${key}/train.json --plot metrics/${key}/train_loss.csv
        --out models/${key}
      deps:
        - params.checked
        - data/datasets/${item.variant}.zarr
        - pipeline/__init__.py
        - pipeline/config/__init__.py
        - pipeline/config/experiments.py
        - pipeline/config/parse.py
        - pipeline/config/sections.py
        - pipeline/config/stages.py
        - pipeline/config/yaml_file.py
        - pipeline/errors.py
        - pipeline/execution/__init__.py
        - pipeline/execution/executors.py
        - pipeline/execution/ray_executor.py
        - pipeline/execution/resources.py
        - pipeline/execution/threads.py
        - pipeline/execution/work.py
        - pipeline/features/__init__.py
        - pipeline/features/models/__init__.py
        - pipeline/features/models/loading.py
        - pipeline/interrupts.py
        - pipeline/process.py
        - pipeline/prompt.py
        - pipeline/schema.py
        - pipeline/stages/__init__.py
        - pipeline/stages/report.py
        - pipeline/stages/runner.py
        - pipeline/store/__init__.py
        - pipeline/store/cache.py
        - pipeline/store/codecs.py
        - pipeline/store/digests.py
        - pipeline/store/identity.py
        - pipeline/store/leftovers.py
        - pipeline/store/locks.py
        - pipeline/store/manifest.py
        - pipeline/store/outputs.py
        - pipeline/store/reader.py
        - pipeline/store/stats.py
        - pipeline/store/writer.py
        - s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - stages/train.py
        - trainer/__init__.py
        - trainer/checkpoint.py
        - trainer/data.py
        - trainer/episodes.py
        - trainer/model.py
        - trainer/normalize.py
        - trainer/stages/__init__.py
        - trainer/stages/common.py
        - trainer/stages/train.py
        - trainer/train.py
        - trainer/windows.py
      params:
        - experiments.${key}.variant
        - experiments.${key}.train
      outs:
        - models/${key}
      metrics:
        - metrics/${key}/train.json:
            cache: false
      plots:
        - metrics/${key}/train_loss.csv:
            cache: false
            x: step
            y: loss

  # Held-out episodes of the training variant and every episode of each eval_on variant, from
  # the datasets folder (DVC cannot list a list's entries as deps: any dataset's change re-runs
  # evaluation, which is cheap; training is not re-run).
  evaluate:
    foreach: ${experiments}
    do:
      cmd: >-
        python stages/evaluate.py ${key} --model models/${key} --datasets data/datasets
        --plots metrics/${key}/eval_by_step --out metrics/${key}/eval.json
      deps:
        - params.checked
        - models/${key}
        - data/datasets
        - pipeline/__init__.py
        - pipeline/config/__init__.py
        - pipeline/config/experiments.py
        - pipeline/config/parse.py
        - pipeline/config/sections.py
        - pipeline/config/stages.py
        - pipeline/config/yaml_file.py
        - pipeline/errors.py
        - pipeline/execution/__init__.py
        - pipeline/execution/executors.py
        - pipeline/execution/ray_executor.py
        - pipeline/execution/resources.py
        - pipeline/execution/threads.py
        - pipeline/execution/work.py
        - pipeline/features/__init__.py
        - pipeline/features/channels.py
        - pipeline/features/encoder.py
        - pipeline/features/models/__init__.py
        - pipeline/features/models/depth.py
        - pipeline/features/models/grounded_sam2.py
        - pipeline/features/models/loading.py
        - pipeline/features/models/sam2_video.py
        - pipeline/interrupts.py
        - pipeline/process.py
        - pipeline/prompt.py
        - pipeline/schema.py
        - pipeline/stages/__init__.py
        - pipeline/stages/report.py
        - pipeline/stages/runner.py
        - pipeline/store/__init__.py
        - pipeline/store/cache.py
        - pipeline/store/codecs.py
        - pipeline/store/digests.py
        - pipeline/store/identity.py
        - pipeline/store/leftovers.py
        - pipeline/store/locks.py
        - pipeline/store/manifest.py
        - pipeline/store/outputs.py
        - pipeline/store/reader.py
        - pipeline/store/stats.py
        - pipeline/store/writer.py
        - s2-zarr-codecs/s2_zarr_codecs/__init__.py
        - stages/evaluate.py
        - trainer/__init__.py
        - trainer/checkpoint.py
        - trainer/data.py
        - trainer/episodes.py
        - trainer/evaluate.py
        - trainer/model.py
        - trainer/normalize.py
        - trainer/policy.py
        - trainer/stages/__init__.py
        - trainer/stages/common.py
        - trainer/stages/evaluate.py
        - trainer/train.py
        - trainer/windows.py
      params:
        - experiments.${key}.variant
        - experiments.${key}.eval
      metrics:
        - metrics/${key}/eval.json:
            cache: false
      plots:
        - metrics/${key}/eval_by_step:
            cache: false
            x: action_step
            y: mse
