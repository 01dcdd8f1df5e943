# The stage graph (see DESIGN.md). Every path lives here; each stage lists only the params keys
# it reads, so DVC re-runs exactly the stages a params change affects.
stages:
  import:
    foreach: ${sources}
    do:
      cmd: python stages/import_source.py ${key} data/imported/${key}.zarr
      deps:
        - ${item.path}
        - stages/import_source.py
        - pipeline/sources
        - pipeline/store.py
        - pipeline/schema.py
        - pipeline/config.py
      params:
        - sources.${key}
      outs:
        - data/imported/${key}.zarr
