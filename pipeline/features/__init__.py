"""The spatial-semantic observation: the encoder (Grounded-SAM2 masks, Depth-Anything-V2
depth), the channels as stores keep them, the simulator's ground truth, the prompt rule and
the models (`models/`, no Ray). Datasets are built and deployed policies see through here.

This file imports nothing: a stage or the trainer depends on exactly the modules it uses
(`encoder`, `ground_truth`, `models.loading`), as dvc.yaml's code deps record.
"""
