"""Grounded-SAM2: Grounding DINO turns a prompt into boxes, SAM2 turns each box into a mask.

Both run on batches of frames. Grounding DINO goes through transformers' own processor with the
PIL image backend pinned, so its input does not change with whether torchvision is installed.
SAM2's image processor in transformers needs torchvision, so its pre/post-processing is written
here, step for step as transformers' torchvision path does it (resize to the model's square input,
uint8 bilinear antialiased resize, ImageNet normalisation, boxes scaled to the input, low-res
logits upsampled bilinearly to the frame), which gives the same tensors where torchvision exists.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, ExitStack, contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.errors import ConfigError, ModelError, SourceError
from pipeline.features.models.loading import FETCH_HINT, ResolvedModel, load, read_json
from pipeline.prompt import Prompt


@contextmanager
def frame_size_errors(role: str, frames: np.ndarray) -> Iterator[None]:
    """A processor that cannot resize frames (1 x 500 pixels, say) becomes one clear error."""
    try:
        yield
    except ValueError as exc:
        h, w = frames.shape[1:3]
        raise SourceError(
            f"frames of {h}x{w} pixels cannot be prepared for the {role} model "
            f"({str(exc).splitlines()[0][:120]}); use frames of a less extreme size"
        ) from exc


def text_limit(config: Any, tokenizer: Any) -> int:
    """The most tokens Grounding DINO takes for a prompt, from the model's own config: its
    `max_text_len` (the query-to-token logits are that wide), its text encoder's position
    embeddings and the tokenizer's `model_max_length`, whichever is least. The real model takes
    256; the smoke models 64."""
    limits = [
        getattr(config, "max_text_len", None),
        getattr(getattr(config, "text_config", None), "max_position_embeddings", None),
        getattr(tokenizer, "model_max_length", None),
    ]
    return min(int(n) for n in limits if isinstance(n, int) and 0 < n < 10**9)


def check_prompt_tokens(tokenizer: Any, limit: int, prompt: Prompt, model: str) -> None:
    """Refuse a prompt whose tokens (special tokens included) the text encoder cannot take:
    the model would fail on it, or drop the classes past its limit without a word."""
    count = len(tokenizer(prompt.text)["input_ids"])
    if count > limit:
        raise ConfigError(
            f"prompt {_short(prompt.text)} is {count} tokens for the detector's text encoder "
            f"({model}), which takes at most {limit}: name fewer or shorter classes"
        )


def check_detector_prompt(model: ResolvedModel, prompt: Prompt) -> None:
    """`check_prompt_tokens` with the detector's config and tokenizer alone (no weights): what
    a stage's driver checks before any worker loads the model."""
    from transformers import AutoConfig, AutoTokenizer

    config = load("config", model, AutoConfig.from_pretrained)
    tokenizer = load("tokenizer", model, AutoTokenizer.from_pretrained)
    check_prompt_tokens(tokenizer, text_limit(config, tokenizer), prompt, model.id)


def _short(text: str) -> str:
    return repr(text) if len(text) <= 60 else repr(text[:57] + "...")


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@contextmanager
def _tf32(enabled: bool) -> Iterator[None]:
    matmul, cudnn = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = matmul, cudnn


def autocast(device: torch.device, enabled: bool) -> AbstractContextManager[Any]:
    """On CUDA: bf16 autocast + TF32 (SAM2, depth) or strict fp32 (Grounding DINO, `enabled`
    False). A no-op on CPU, where bf16 would only be slower and results would drift."""
    if device.type != "cuda":
        return nullcontext()
    stack = ExitStack()
    stack.enter_context(_tf32(enabled))
    stack.enter_context(torch.autocast("cuda", dtype=torch.bfloat16, enabled=enabled))
    return stack


def frames_nchw(frames: np.ndarray, device: torch.device) -> torch.Tensor:
    """(N,H,W,3) uint8 → contiguous (N,3,H,W) uint8, the layout torchvision's processors use."""
    if not (frames.flags.writeable and frames.flags.c_contiguous):
        frames = np.array(frames)  # torch refuses read-only arrays (zarr and PIL hand those out)
    return torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous().to(device)


@dataclass
class Detections:
    """One frame's detections, best first: xyxy boxes in frame pixels, scores, class indices.

    `labels` index the prompt's classes (-1: no class token above the text threshold);
    `phrases` are Grounding DINO's own label strings (the tokens above the text threshold).
    """

    boxes: np.ndarray  # (n, 4) float32
    scores: np.ndarray  # (n,) float32
    labels: np.ndarray  # (n,) int64
    phrases: list[str]

    @staticmethod
    def empty() -> Detections:
        return Detections(
            np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64), []
        )

    def __len__(self) -> int:
        return len(self.scores)


class GroundingDino:
    """Grounding DINO (`GroundingDinoForObjectDetection`), fp32 on every device."""

    def __init__(
        self, model: ResolvedModel, device: torch.device, shortest_edge: int | None = None
    ) -> None:
        from transformers import AutoTokenizer, GroundingDinoForObjectDetection
        from transformers.models.grounding_dino.image_processing_pil_grounding_dino import (
            GroundingDinoImageProcessorPil,
        )
        from transformers.models.grounding_dino.processing_grounding_dino import (
            GroundingDinoProcessor,
        )

        self.info = model
        self.device = device
        extra: dict[str, Any] = {}
        if shortest_edge is not None:  # keep the processor's 800:1333 aspect limit
            extra["size"] = {
                "shortest_edge": shortest_edge,
                "longest_edge": round(shortest_edge * 1333 / 800),
            }
        image_processor = load(
            "image processor", model, GroundingDinoImageProcessorPil.from_pretrained, **extra
        )
        tokenizer = load("tokenizer", model, AutoTokenizer.from_pretrained)
        self.processor = GroundingDinoProcessor(image_processor, tokenizer)
        self.model = load("weights", model, GroundingDinoForObjectDetection.from_pretrained)
        self.model.to(device).eval()
        self.text_limit = text_limit(self.model.config, tokenizer)
        self._fits: set[str] = set()  # prompts checked against the limit

    def class_spans(self, input_ids: list[int], n_classes: int) -> list[list[int]]:
        """Token positions of each prompt class (between the `.` separators)."""
        dot = self.processor.tokenizer.convert_tokens_to_ids(".")
        special = set(self.processor.tokenizer.all_special_ids)
        spans: list[list[int]] = [[]]
        for pos, tok in enumerate(input_ids):
            if tok == dot:
                spans.append([])
            elif tok not in special:
                spans[-1].append(pos)
        # The prompt ends in ".", so the last span (before [SEP]) is empty; a class that is all
        # [UNK] keeps its place with an empty span and so never wins a label.
        return (spans + [[] for _ in range(n_classes)])[:n_classes]

    @torch.inference_mode()
    def detect(
        self,
        frames: np.ndarray,
        prompt: Prompt,
        box_threshold: float,
        text_threshold: float,
        max_detections: int,
    ) -> list[Detections]:
        """Detections for each frame of a (N,H,W,3) uint8 batch, for the parsed `prompt`."""
        from transformers.image_transforms import center_to_corners_format

        n, h, w = frames.shape[:3]
        if prompt.text not in self._fits:
            check_prompt_tokens(self.processor.tokenizer, self.text_limit, prompt, self.info.id)
            self._fits.add(prompt.text)
        with frame_size_errors("detector", frames):
            enc = self.processor(
                images=list(frames),
                text=[prompt.text] * n,
                return_tensors="pt",
                input_data_format="channels_last",  # said, not guessed from the shape
            )
        enc = {k: v.to(self.device) for k, v in enc.items()}
        # fp32, TF32 off: boxes are sensitive to precision. A frame so small that a feature
        # level is one pixel fails in the model's group norm: the same clear error.
        with autocast(self.device, False), frame_size_errors("detector", frames):
            out = self.model(**enc)
        probs = torch.sigmoid(out.logits.float())  # (N, queries, max_text_len)
        scores = probs.max(dim=-1).values
        boxes: torch.Tensor = center_to_corners_format(out.pred_boxes.float())  # type: ignore[assignment]
        boxes = boxes * torch.tensor([w, h, w, h], dtype=torch.float32, device=boxes.device)
        ids = enc["input_ids"][0].tolist()
        spans = self.class_spans(ids, len(prompt.classes))
        results = []
        for i in range(n):
            keep = torch.nonzero(scores[i] > box_threshold).flatten()
            order = torch.argsort(scores[i, keep], descending=True, stable=True)[:max_detections]
            keep = keep[order]
            p = probs[i, keep]  # (n_i, max_text_len)
            results.append(
                Detections(
                    boxes=boxes[i, keep].cpu().numpy(),
                    scores=scores[i, keep].cpu().numpy(),
                    labels=self._labels(p, spans, text_threshold),
                    phrases=self._phrases(p, ids, text_threshold),
                )
            )
        return results

    @staticmethod
    def _labels(p: torch.Tensor, spans: list[list[int]], text_threshold: float) -> np.ndarray:
        if len(p) == 0:
            return np.zeros(0, np.int64)
        per_class = torch.stack(
            [
                p[:, s].max(dim=-1).values if s else torch.zeros(len(p), device=p.device)
                for s in spans
            ],
            dim=-1,
        )
        best = per_class.max(dim=-1)
        labels = torch.where(best.values > text_threshold, best.indices, -1)
        return labels.cpu().numpy().astype(np.int64)

    def _phrases(self, p: torch.Tensor, ids: list[int], text_threshold: float) -> list[str]:
        """As transformers labels a box: the tokens above the threshold, first and last excluded."""
        hits = p > text_threshold
        hits[:, 0] = False
        hits[:, hits.shape[-1] - 1 :] = False
        token_ids = [[ids[j] for j in row.nonzero().flatten().tolist()] for row in hits.cpu()]
        return list(self.processor.batch_decode(token_ids))


class Sam2:
    """SAM2 (`Sam2Model`): one image embedding per frame, one mask per box, batched."""

    def __init__(
        self,
        model: ResolvedModel,
        device: torch.device,
        *,
        amp: bool = True,
        decode_batch: int = 16,
    ) -> None:
        self.info = model
        self.device = device
        self.amp = amp  # bf16 autocast on CUDA
        self.decode_batch = decode_batch
        self.model = self._load(model)
        self.model.to(device).eval()
        cfg = _sam2_preprocess_config(model.path)
        self.mean: tuple[float, ...] = cfg["mean"]
        self.std: tuple[float, ...] = cfg["std"]
        self.rescale: float = cfg["rescale"]
        side = self.model.config.prompt_encoder_config.image_size
        if cfg["size"] not in (None, (side, side)):
            raise ModelError(
                f"segmenter model {model.id}: preprocessor size {cfg['size']} does not match "
                f"the model's input side {side}; {FETCH_HINT}"
            )
        self.size = (side, side)

    def _load(self, model: ResolvedModel) -> Any:
        """The image model; it loads a video checkpoint too (the Hub's facebook/sam2.1-hiera-*
        are `sam2_video`), leaving out the memory weights it has no use for."""
        from transformers import Sam2Config, Sam2Model

        saved = read_json(model.path / "config.json")
        if saved.get("model_type") != "sam2_video":
            return load("weights", model, Sam2Model.from_pretrained)
        # The image model's parts of the video config, so transformers need not warn that a
        # `sam2_video` config builds a `sam2` model (the memory weights are left out anyway).
        parts = ("vision_config", "prompt_encoder_config", "mask_decoder_config")
        config = load(
            "config", model, lambda _: Sam2Config(**{k: saved[k] for k in parts if k in saved})
        )
        return load("weights", model, Sam2Model.from_pretrained, config=config)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """(N,3,H,W) uint8 → (N,3,S,S) float32, the resize and normalisation of transformers."""
        resized = resize_uint8_bilinear(images, self.size)
        mean = torch.tensor(self.mean, device=images.device) * (1.0 / self.rescale)
        std = torch.tensor(self.std, device=images.device) * (1.0 / self.rescale)
        return (resized.to(torch.float32) - mean[:, None, None]) / std[:, None, None]

    def scale_boxes(self, boxes: torch.Tensor, frame_hw: tuple[int, int]) -> torch.Tensor:
        """xyxy frame pixels → xyxy model-input pixels (the input is a square of `size`)."""
        old_h, old_w = frame_hw
        new_h, new_w = self.size
        coords = boxes.to(torch.float32).reshape(-1, 2, 2).clone()
        coords[..., 0] = coords[..., 0] * (new_w / old_w)
        coords[..., 1] = coords[..., 1] * (new_h / old_h)
        return coords.reshape(-1, 4)

    def amp_context(self) -> AbstractContextManager[Any]:
        return autocast(self.device, self.amp)

    @torch.inference_mode()
    def embed_pixels(self, pixel_values: torch.Tensor) -> list[torch.Tensor]:
        """The bare image encoder: multi-scale embeddings of pre-processed (N,3,S,S) input."""
        with self.amp_context():
            embeddings: list[torch.Tensor] = self.model.get_image_embeddings(pixel_values)
        return embeddings

    def embed(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Pre-process and encode a (N,3,H,W) uint8 batch."""
        return self.embed_pixels(self.preprocess(images))

    @torch.inference_mode()
    def decode(
        self, embeddings: list[torch.Tensor], frame_index: torch.Tensor, boxes: torch.Tensor
    ) -> torch.Tensor:
        """Low-res mask logits (M, h, w) for M boxes (model-input pixels) on frames `frame_index`.

        Every box is its own decoder batch element, so frames with different numbers of boxes go
        through together; the decoder treats boxes independently, as with one frame at a time.
        """
        chunks = []
        for start in range(0, len(boxes), self.decode_batch):
            sel = frame_index[start : start + self.decode_batch]
            with self.amp_context():
                out = self.model(
                    image_embeddings=[e[sel] for e in embeddings],
                    input_boxes=boxes[start : start + self.decode_batch, None, :],
                    multimask_output=False,
                )
            chunks.append(out.pred_masks[:, 0, 0].float())
        if not chunks:
            h, w = embeddings[0].shape[-2:]
            return torch.zeros((0, h, w), device=self.device)
        return torch.cat(chunks)

    @staticmethod
    def upsample(logits: torch.Tensor, frame_hw: tuple[int, int]) -> torch.Tensor:
        """Low-res logits (M,h,w) → frame-size logits (M,H,W); threshold at 0 for a binary mask."""
        if len(logits) == 0:
            return logits.new_zeros((0, *frame_hw))
        return F.interpolate(logits[:, None], frame_hw, mode="bilinear", align_corners=False)[:, 0]

    def segment(self, frames: np.ndarray, boxes: Sequence[np.ndarray]) -> list[torch.Tensor]:
        """Frame-size mask logits (n_i, H, W) per frame of a (N,H,W,3) uint8 batch."""
        images = frames_nchw(frames, self.device)
        hw = (frames.shape[1], frames.shape[2])
        counts = [len(b) for b in boxes]
        if sum(counts) == 0:
            return [torch.zeros((0, *hw), device=self.device) for _ in counts]
        embeddings = self.embed(images)
        index = torch.repeat_interleave(
            torch.arange(len(counts), device=self.device),
            torch.tensor(counts, device=self.device),
        )
        flat = torch.from_numpy(np.concatenate([b for b in boxes if len(b)])).to(self.device)
        low = self.decode(embeddings, index, self.scale_boxes(flat, hw))
        full = self.upsample(low, hw)
        return list(torch.split(full, counts))


def resize_uint8_bilinear(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Antialiased bilinear resize of (N,C,H,W) uint8, rounding as torchvision's v2 resize does.

    torchvision interpolates uint8 natively on AVX2 CPUs, and in float32 then rounds elsewhere;
    doing the same here reproduces its pixels exactly.
    """
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    native = images.device.type == "cpu" and "AVX2" in torch.backends.cpu.get_cpu_capability()
    if native:
        return F.interpolate(
            images, size=size, mode="bilinear", align_corners=False, antialias=True
        )
    out = F.interpolate(
        images.to(torch.float32), size=size, mode="bilinear", align_corners=False, antialias=True
    )
    return out.round_().to(torch.uint8)


def _sam2_preprocess_config(path: Path) -> dict[str, Any]:
    """Size, mean, std and rescale factor from the saved (pre)processor config, else defaults."""
    cfg: dict[str, Any] = {}
    if (path / "preprocessor_config.json").is_file():
        cfg = read_json(path / "preprocessor_config.json")
    elif (path / "processor_config.json").is_file():
        cfg = read_json(path / "processor_config.json").get("image_processor", {})
    size = cfg.get("size") or {}
    side = size.get("longest_edge") or size.get("height")
    return {
        "size": None
        if side is None
        else (int(size.get("height", side)), int(size.get("width", side))),
        "mean": tuple(cfg.get("image_mean", IMAGENET_MEAN)),
        "std": tuple(cfg.get("image_std", IMAGENET_STD)),
        "rescale": float(cfg.get("rescale_factor", 1 / 255)),
    }
