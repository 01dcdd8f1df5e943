"""The pipeline's stages, one module each: `importing` (import@<source>), `depth`
(depth@<source>), `segment` (segment@<variant>), `assemble` (assemble@<variant>); the trainer's
are in `trainer.stages`. Each exports `STAGE`, a `runner.Stage` spec, and the library function
the `s2` command calls too, with one shape: `build(section, *input stores, out, *, force,
progress) -> Report`. The model stages describe their work as tasks (`tasks.py`) for an
executor (`pipeline.execution`); the driver alone writes the output, episode by episode.

This file imports nothing: a stage script loads its own stage module and what that imports,
which is exactly its code dependencies in dvc.yaml.
"""
