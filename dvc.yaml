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
        - pipeline/config.py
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
        - pipeline/config.py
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
        - pipeline/config.py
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
        - pipeline/config.py
      params:
        - variants.${key}
      outs:
        - data/datasets/${key}.zarr
