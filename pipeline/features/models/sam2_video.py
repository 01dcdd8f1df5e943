"""SAM2's video model (`Sam2VideoModel`): box-prompted masks carried from frame to frame.

The image model's pre- and post-processing (`Sam2`: the resize and normalisation of
transformers' torchvision path, boxes scaled to the square input, low-res logits upsampled to
the frame) serve here unchanged, so `Sam2VideoProcessor` (whose video processor needs
torchvision) is not used: the boxes go into the model's inference session as that processor
puts them (two points labelled 2 and 3, in model-input pixels), and the session streams one
frame at a time, keeping only what the memory bank can still reach.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from pipeline.errors import ModelError
from pipeline.features.models.grounded_sam2 import Sam2, frames_nchw
from pipeline.features.models.loading import FETCH_HINT, ResolvedModel, load, read_json

VIDEO_MODEL_TYPE = "sam2_video"
BOX_LABELS = (2, 3)  # SAM2's point labels of a box's top-left and bottom-right corners


@dataclass
class VideoTrack:
    """One tracking run: the model's inference session, from a detection to the next."""

    session: Any  # transformers' Sam2VideoInferenceSession
    frame_hw: tuple[int, int]
    objects: int
    frames: int = 0  # frames seen, the prompted one included


class Sam2Video(Sam2):
    """`Sam2VideoModel` on the folder the image model loads from (a `sam2_video` checkpoint
    holds both: the image model's weights and the memory attention, encoder and pointers)."""

    def _load(self, model: ResolvedModel) -> Any:
        from transformers import Sam2VideoModel

        config = read_json(model.path / "config.json")
        if config.get("model_type") != VIDEO_MODEL_TYPE:
            raise ModelError(
                f"segmenter model {model.id}: {model.path} holds SAM2's image model only "
                f"(model_type {config.get('model_type')!r}), without the memory weights that "
                f"segment.mode: track needs; use a {VIDEO_MODEL_TYPE} checkpoint (as "
                f"facebook/sam2.1-hiera-* are) or segment.mode: frame; {FETCH_HINT}"
            )
        return load("weights", model, Sam2VideoModel.from_pretrained)

    @property
    def reach(self) -> int:
        """Frames back that the memory bank reads: its memories and its object pointers."""
        cfg = self.model.config
        return max(int(cfg.num_maskmem), int(cfg.max_object_pointers_in_encoder))

    def _pixels(self, frame: np.ndarray) -> torch.Tensor:
        return self.preprocess(frames_nchw(frame[None], self.device))[0]

    @torch.inference_mode()
    def start(self, frame: np.ndarray, boxes: np.ndarray) -> tuple[VideoTrack, torch.Tensor]:
        """A new track from `boxes` (n, 4) xyxy frame pixels on `frame` (H, W, 3) uint8, n >= 1:
        the track and the frame's frame-size mask logits (n, H, W), one object per box."""
        from transformers.models.sam2_video.modeling_sam2_video import Sam2VideoInferenceSession

        hw = (frame.shape[0], frame.shape[1])
        session = Sam2VideoInferenceSession(
            video_height=hw[0],
            video_width=hw[1],
            inference_device=self.device,
            inference_state_device=self.device,
            video_storage_device=self.device,
            dtype=torch.float32,
        )
        scaled = self.scale_boxes(torch.from_numpy(np.asarray(boxes, np.float32)), hw)
        labels = torch.tensor([[list(BOX_LABELS)]], dtype=torch.int32, device=self.device)
        for obj in range(len(scaled)):
            idx = session.obj_id_to_idx(obj)
            coords = scaled[obj].reshape(1, 1, 2, 2).to(self.device)
            session.add_point_inputs(idx, 0, {"point_coords": coords, "point_labels": labels})
        session.obj_with_new_inputs = list(range(len(scaled)))
        track = VideoTrack(session, hw, len(scaled))
        return track, self.step(track, frame)

    @torch.inference_mode()
    def step(self, track: VideoTrack, frame: np.ndarray) -> torch.Tensor:
        """The next frame of `track`: frame-size mask logits (n, H, W) of its objects."""
        t = track.frames
        pixels = self._pixels(frame)
        with self.amp_context():
            out = self.model(inference_session=track.session, frame_idx=t, frame=pixels)
        track.frames += 1
        self._forget(track, t)
        low = out.pred_masks[:, 0].float()  # (n, h, w) low-res logits, as the image model's
        return self.upsample(low, track.frame_hw)

    def _forget(self, track: VideoTrack, t: int) -> None:
        """Drop what no later frame reads: the frames seen (features are computed as a frame
        arrives) and the outputs further back than the memory bank reaches."""
        session = track.session
        session.processed_frames.pop(t, None)
        old = t - self.reach
        for out in session.output_dict_per_obj.values():
            out["non_cond_frame_outputs"].pop(old, None)
        for tracked in session.frames_tracked_per_obj.values():
            tracked.pop(old, None)
