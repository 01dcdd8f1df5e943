# The stage graph (see DESIGN.md). Every path lives here; each stage lists only the params keys
# it reads, so DVC re-runs exactly the stages a params change affects: a new prompt re-runs
# segment@ and assemble@ of its variant, a depth setting every depth@ and assemble@, and `ray.*`
# (where the models run, not what they compute) nothing. Model folders (`models.dir`) are deps,
# so replacing the weights re-runs the stages that use them.
stages:
  import:
    foreach: ${sources}
    do:
      cmd: python stages/import_source.py ${key} --out data/imported/${key}.zarr
      deps:
        - ${item.path}
        - stages/import_source.py
        - pipeline/run_stage.py
        - pipeline/sources
        - pipeline/store.py
        - pipeline/schema.py
        - pipeline/config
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
        - data/imported/${key}.zarr
        - ${models.dir}/depth
        - stages/depth.py
        - pipeline/run_stage.py
        - pipeline/derived
        - pipeline/distributed.py
        - pipeline/features.py
        - pipeline/models
        - pipeline/store.py
        - pipeline/schema.py
        - pipeline/config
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
        - data/imported/${item.source}.zarr
        - ${models.dir}/detector
        - ${models.dir}/segmenter
        - stages/segment.py
        - pipeline/run_stage.py
        - pipeline/derived
        - pipeline/distributed.py
        - pipeline/features.py
        - pipeline/models
        - pipeline/store.py
        - pipeline/schema.py
        - pipeline/config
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
        - data/imported/${item.source}.zarr
        - data/features/${item.source}/depth.zarr
        - data/features/${key}/mask.zarr
        - stages/assemble.py
        - pipeline/run_stage.py
        - pipeline/derived/assemble.py
        - pipeline/stats.py
        - pipeline/store.py
        - pipeline/schema.py
        - pipeline/config
      params:
        - variants.${key}
      outs:
        - data/datasets/${key}.zarr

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
        - data/datasets/${item.variant}.zarr
        - stages/train.py
        - pipeline/run_stage.py
        - trainer/stages.py
        - trainer/data.py
        - trainer/model.py
        - trainer/train.py
        - trainer/checkpoint.py
        - pipeline/stats.py
        - pipeline/store.py
        - pipeline/schema.py
        - pipeline/config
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
        - models/${key}
        - data/datasets
        - stages/evaluate.py
        - pipeline/run_stage.py
        - trainer
        - pipeline/features.py
        - pipeline/store.py
        - pipeline/schema.py
        - pipeline/config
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
