"""The trainer's DVC stages, train@<experiment> (`train.py`) and evaluate@<experiment>
(`evaluate.py`), as `Stage` specs for `pipeline.stages.runner.main`, with the shape of every
stage: NAME's section, then `build(section, *inputs, out, *, force, progress, **outputs) ->
report`. One module each, so editing evaluation code never re-runs training (dvc.yaml's code
deps are each stage script's imports). This file imports nothing.
"""
