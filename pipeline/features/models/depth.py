"""Depth-Anything-V2 (`DepthAnythingForDepthEstimation`): relative disparity at frame size.

Input goes through transformers' DPT processor with the PIL backend pinned (keep aspect ratio,
multiple of 14, bicubic), so it does not change with whether torchvision is installed; the
prediction is resized back to the frame bicubically, as `post_process_depth_estimation` does,
but for the whole batch at once. Normalisation into [0, 1] lives in `pipeline.features`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.features.models.grounded_sam2 import autocast, frame_size_errors
from pipeline.features.models.loading import ResolvedModel, load


class DepthAnything:
    """Relative inverse depth (larger is nearer; unknown scale and shift)."""

    def __init__(self, model: ResolvedModel, device: torch.device, *, amp: bool = True) -> None:
        from transformers import DepthAnythingForDepthEstimation
        from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

        self.info = model
        self.device = device
        self.amp = amp  # bf16 autocast on CUDA
        self.processor = load("image processor", model, DPTImageProcessorPil.from_pretrained)
        self.model = load("weights", model, DepthAnythingForDepthEstimation.from_pretrained)
        self.model.to(device).eval()

    def preprocess(self, frames: np.ndarray) -> torch.Tensor:
        # channels_last said, not guessed: a frame 3 or 1 pixels high is not channels-first.
        with frame_size_errors("depth", frames):
            pixel_values: torch.Tensor = self.processor(
                images=list(frames), return_tensors="pt", input_data_format="channels_last"
            )["pixel_values"]
        return pixel_values.to(self.device)

    @torch.inference_mode()
    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """The bare model: (N,3,h,w) → (N,h,w) disparity at the model's resolution, float32."""
        with autocast(self.device, self.amp):
            out = self.model(pixel_values=pixel_values)
        return out.predicted_depth.float()

    @torch.inference_mode()
    def predict(self, frames: np.ndarray) -> torch.Tensor:
        """(N,H,W,3) uint8 frames → (N,H,W) float32 disparity, on the model's device."""
        pixel_values = self.preprocess(frames)
        with frame_size_errors("depth", frames):
            depth = self.forward(pixel_values)
        size = (frames.shape[1], frames.shape[2])
        return F.interpolate(depth[:, None], size=size, mode="bicubic", align_corners=False)[:, 0]
