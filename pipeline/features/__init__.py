"""The spatial-semantic observation: the encoder (Grounded-SAM2 masks, Depth-Anything-V2
depth), the channels as stores keep them, the simulator's ground truth, the prompt rule and
the models (`models/`, no Ray). Datasets are built and deployed policies see through here.
"""

from pipeline.features.encoder import (
    SMOKE_WARNING,
    MaskResult,
    SpatialSemanticEncoder,
    box_masks,
    fuse_masks,
    normalize_depth,
    normalize_prompt,
    prompt_classes,
    spatial_semantic,
    stored_depth,
    stored_mask,
)

__all__ = [
    "SMOKE_WARNING",
    "MaskResult",
    "SpatialSemanticEncoder",
    "box_masks",
    "fuse_masks",
    "normalize_depth",
    "normalize_prompt",
    "prompt_classes",
    "spatial_semantic",
    "stored_depth",
    "stored_mask",
]
