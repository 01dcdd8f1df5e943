"""`s2 models tiny DIR`: randomly initialised smoke models of the three real architectures.

Same classes as the real weights (GroundingDinoForObjectDetection, Sam2VideoModel, which
Sam2Model loads too, as it loads the Hub's facebook/sam2.1-hiera-*, and
DepthAnythingForDepthEstimation), tiny configs, their processors and a BERT WordPiece tokenizer
built here from a letter-level vocabulary (so no download), written with `save_pretrained`: they
load through exactly the code real weights do. Each directory carries `s2_smoke_model.json`;
whatever is built with them is marked `smoke_models: true`. Their masks and depth mean nothing.
"""

from __future__ import annotations

import json
import string
from pathlib import Path
from typing import Any

import torch

from pipeline.config import TinyModelsConfig, flag, parse_section
from pipeline.errors import ModelError
from pipeline.features.models.grounded_sam2 import IMAGENET_MEAN, IMAGENET_STD
from pipeline.features.models.loading import ROLES, SMOKE_MARKER, Role

# Input sides, in the saved configs the real processors read (`size` of the image processors,
# SAM2's `image_size`), sized to the frames they see (64-128 px): the smoke models' time goes to
# the pipeline around them, not to upsampling frames to the real models' 800 / 1024 / 518 px.
# The real sizes stay covered by benchmarks/features.py and benchmarks/pipeline.py.
SAM2_SIZE = 64  # tiny SAM2 square input (real: 1024): a 4x4 image embedding, 16x16 mask logits
DINO_SIZE = 64  # tiny Grounding DINO shortest edge (real: 800), longest edge twice that
DINO_D_MODEL = 64  # at 64 px the extra (4th) feature level is 1x1; GroupNorm(32 groups) accepts
# a one-frame batch there only with >= 2 channels a group
SAM2_HIDDEN = 128  # the video model's memory is 64 channels wide (its cross-attention's
# fixed key width), and its object pointers are cut into two or more memory-wide tokens
# The tiny memory bank: one small layer of memory attention, the real model's memory length.
TINY_MEMORY = {
    "memory_attention_num_layers": 1,
    "memory_attention_feed_forward_hidden_size": 64,
    "memory_fuser_num_layers": 1,
    "memory_fuser_intermediate_dim": 64,
}
DEPTH_SIZE = 28  # tiny Depth-Anything input (real: 518); a multiple of the patch size 14


def _any(**kwargs: Any) -> dict[str, Any]:
    """Config kwargs that transformers' typed configs accept but do not declare to mypy."""
    return kwargs


def tiny_vocab() -> dict[str, int]:
    """Special tokens, punctuation, letters and digits, whole and as `##` continuations."""
    chars = string.ascii_lowercase + string.digits
    tokens = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", *".,-'/", *chars]
    tokens += ["##" + c for c in chars]
    return {t: i for i, t in enumerate(tokens)}


def marker(role: Role, seed: int) -> str:
    return json.dumps(
        {
            "smoke_models": True,
            "role": role,
            "seed": seed,
            "created_by": "s2 models tiny",
            "note": "randomly initialised tiny model: its masks and depth are NOT meaningful",
        },
        indent=2,
    )


def tiny_detector_config() -> Any:
    from transformers import BertConfig, GroundingDinoConfig, SwinConfig

    vocab = tiny_vocab()
    swin = SwinConfig(
        embed_dim=8,
        depths=[1, 1, 1, 1],
        num_heads=[1, 1, 1, 1],
        window_size=4,
        image_size=DINO_SIZE,
        **_any(out_features=["stage2", "stage3", "stage4"]),
    )
    bert = BertConfig(
        vocab_size=len(vocab),
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=32,
        max_position_embeddings=64,
    )
    config = GroundingDinoConfig(
        backbone_config=swin,
        text_config=bert,
        d_model=DINO_D_MODEL,
        encoder_layers=1,
        decoder_layers=2,  # 1 breaks the tying of the per-layer box heads
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_n_points=2,
        decoder_n_points=2,
        num_queries=30,
        max_text_len=64,
    )
    return config


def save_detector(out: Path, config: Any, shortest_edge: int, longest_edge: int) -> None:
    """A random Grounding DINO of `config`, its PIL-backed processor and the offline tokenizer."""
    from transformers import BertTokenizer, GroundingDinoForObjectDetection
    from transformers.models.grounding_dino.image_processing_pil_grounding_dino import (
        GroundingDinoImageProcessorPil,
    )
    from transformers.models.grounding_dino.processing_grounding_dino import (
        GroundingDinoProcessor,
    )

    GroundingDinoForObjectDetection(config).eval().save_pretrained(out)
    tokenizer = BertTokenizer(vocab=tiny_vocab(), do_lower_case=True)
    image_processor = GroundingDinoImageProcessorPil(
        size={"shortest_edge": shortest_edge, "longest_edge": longest_edge}
    )
    GroundingDinoProcessor(image_processor, tokenizer).save_pretrained(out)


def write_detector(out: Path, seed: int) -> None:
    torch.manual_seed(seed)
    save_detector(out, tiny_detector_config(), DINO_SIZE, DINO_SIZE * 2)


def tiny_segmenter_config(side: int = SAM2_SIZE) -> Any:
    """A tiny SAM2 whose square input is `side` px (a multiple of 32: four stride-2 stages)."""
    from transformers import (
        Sam2Config,
        Sam2HieraDetConfig,
        Sam2MaskDecoderConfig,
        Sam2PromptEncoderConfig,
        Sam2VisionConfig,
    )

    s = side
    hiera = Sam2HieraDetConfig(
        hidden_size=8,
        image_size=[s, s],
        blocks_per_stage=[1, 1, 2, 1],
        embed_dim_per_stage=[8, 16, 32, 64],
        num_attention_heads_per_stage=[1, 1, 1, 1],
        window_size_per_stage=[4, 4, 4, 4],
        global_attention_blocks=[3],  # not a stage's first (query-pooling) block
        window_positional_embedding_background_size=[4, 4],
    )
    vision = Sam2VisionConfig(
        backbone_config=hiera,
        backbone_channel_list=[64, 32, 16, 8],
        backbone_feature_sizes=[[s // 4, s // 4], [s // 8, s // 8], [s // 16, s // 16]],
        fpn_hidden_size=SAM2_HIDDEN,
    )
    config = Sam2Config(
        vision_config=vision,
        prompt_encoder_config=Sam2PromptEncoderConfig(
            hidden_size=SAM2_HIDDEN, image_size=s, patch_size=16, mask_input_channels=4
        ),
        mask_decoder_config=Sam2MaskDecoderConfig(
            hidden_size=SAM2_HIDDEN,
            mlp_dim=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            iou_head_hidden_dim=32,
        ),
    )
    return config


def video_config(image: Any, **memory: Any) -> Any:
    """The `Sam2VideoConfig` of the image model `image` (a `Sam2Config`): its vision, prompt
    and mask parts, a memory bank as wide as its features (`memory`: other settings; the
    defaults are the real checkpoints')."""
    from transformers import Sam2VideoConfig

    s = image.prompt_encoder_config.image_size
    hidden = image.vision_config.fpn_hidden_size
    wide = {"memory_attention_hidden_size", "memory_encoder_hidden_size"}
    wide |= {"mask_downsampler_embed_dim", "memory_fuser_embed_dim"}
    return Sam2VideoConfig(
        vision_config=image.vision_config.to_dict(),
        prompt_encoder_config=image.prompt_encoder_config.to_dict(),
        mask_decoder_config=image.mask_decoder_config.to_dict(),
        image_size=s,
        memory_attention_rope_feat_sizes=[s // 16, s // 16],  # the image embedding's side
        **{**dict.fromkeys(wide, hidden), **memory},
    )


def save_segmenter(out: Path, config: Any, memory: dict[str, Any] | None = None) -> None:
    """A random SAM2 of the image `config` saved as the Hub's SAM2.1 repos are: a
    `Sam2VideoModel` checkpoint (memory bank `memory`, default the real one's) whose image
    part is exactly `Sam2Model(config)`'s weights, and the preprocessor config they carry."""
    from transformers import Sam2Model, Sam2VideoModel

    image = Sam2Model(config).eval()
    video = Sam2VideoModel(video_config(config, **(memory or {}))).eval()
    left = video.load_state_dict(image.state_dict(), strict=False).unexpected_keys
    if left:  # the two classes no longer share their image part: say so, do not guess
        raise ModelError(f"Sam2VideoModel has no place for Sam2Model's {left[:3]}")
    video.save_pretrained(out)
    s = config.prompt_encoder_config.image_size
    # Sam2ImageProcessor needs torchvision; its config is plain JSON, written as the Hub has it.
    (out / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "image_processor_type": "Sam2ImageProcessor",
                "processor_class": "Sam2Processor",
                "do_resize": True,
                "size": {"height": s, "width": s},
                "resample": 2,
                "do_rescale": True,
                "rescale_factor": 1 / 255,
                "do_normalize": True,
                "image_mean": list(IMAGENET_MEAN),
                "image_std": list(IMAGENET_STD),
                "do_convert_rgb": True,
                "mask_size": {"height": s // 4, "width": s // 4},
            },
            indent=2,
        )
    )


def write_segmenter(out: Path, seed: int) -> None:
    torch.manual_seed(seed)
    save_segmenter(out, tiny_segmenter_config(), TINY_MEMORY)


def tiny_depth_config() -> Any:
    from transformers import DepthAnythingConfig, Dinov2Config

    backbone = Dinov2Config(
        image_size=DEPTH_SIZE,
        patch_size=14,
        hidden_size=16,
        num_hidden_layers=4,
        num_attention_heads=2,
        reshape_hidden_states=False,
        **_any(intermediate_size=32, out_indices=[1, 2, 3, 4]),
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=16,
        neck_hidden_sizes=[8, 8, 16, 16],
        fusion_hidden_size=8,
        head_hidden_size=8,
    )
    return config


def save_depth(out: Path, config: Any, size: int) -> None:
    """A random Depth-Anything of `config` and the processor Depth-Anything-V2 uses at `size`."""
    from transformers import DepthAnythingForDepthEstimation
    from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

    DepthAnythingForDepthEstimation(config).eval().save_pretrained(out)
    DPTImageProcessorPil(
        size={"height": size, "width": size},
        keep_aspect_ratio=True,
        ensure_multiple_of=14,
        resample=3,  # bicubic, as Depth-Anything-V2's processor
        do_pad=False,
        image_mean=list(IMAGENET_MEAN),
        image_std=list(IMAGENET_STD),
    ).save_pretrained(out)


def write_depth(out: Path, seed: int) -> None:
    torch.manual_seed(seed)
    save_depth(out, tiny_depth_config(), DEPTH_SIZE)


WRITERS = {"detector": write_detector, "segmenter": write_segmenter, "depth": write_depth}


def write_tiny_models(out: str | Path, *, seed: int = 0, force: bool = False) -> dict[Role, Path]:
    """Write `out/detector`, `out/segmenter`, `out/depth`; seconds on a CPU, a few MB. `seed`
    is bounded as `TinyModelsConfig` says."""
    parse_section(TinyModelsConfig, {"seed": seed}, "s2 models tiny", label=flag)
    out = Path(out)
    paths: dict[Role, Path] = {}
    for role in ROLES:
        target = out / role
        if target.exists() and any(target.iterdir()) and not force:
            raise ModelError(f"{target}: already exists and is not empty; pass --force")
        target.mkdir(parents=True, exist_ok=True)
        WRITERS[role](target, seed)
        (target / SMOKE_MARKER).write_text(marker(role, seed) + "\n")
        paths[role] = target
    return paths
