"""Benchmark: SpatialSemanticEncoder vs the bare model forward passes, real-size architectures.

    .venv/bin/python benchmarks/features.py [--frames 4] [--batch 2] [--boxes 4] [--threads 2]

Random weights (no download) in the real architectures: Depth-Anything-V2-Small at 518 px,
SAM2.1 hiera-tiny at 1024 px, Grounding DINO tiny (Swin-T + BERT-base) at 512 px. They are
written once to --workdir with save_pretrained and loaded through the wrapper's own loader.
The same frames go through the wrapper (pre-processing, batching, fusion, normalisation,
copies back to numpy) and through the bare forward passes on inputs prepared beforehand; the
box threshold is 0, so every frame has exactly --boxes boxes for SAM2. Bare and wrapper
alternate (order swapped each repeat), best of --repeat. Prints the split of the bare
segmentation time, then the ratios LAST (wrapper frames/s over bare frames/s; goal >= 0.9 for
depth and for segmentation).
"""

from __future__ import annotations

import sys
from pathlib import Path

# Run as a script, this folder is sys.path[0], where benchmarks/pipeline.py would hide the
# `pipeline` package: the repository root goes first, as in benchmarks/trainer.py.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import os
import tempfile
import time
from collections.abc import Callable

import numpy as np
import torch

from pipeline.config import DepthConfig, ModelsConfig, SegmentConfig
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.models.grounded_sam2 import frames_nchw
from pipeline.features.models.loading import SMOKE_MARKER
from pipeline.features.models.tiny import marker, save_depth, save_detector, save_segmenter
from pipeline.prompt import Prompt

PROMPT = "rice. bowl."


def build_models(workdir: Path) -> None:
    """Real-size configs, random weights; skipped when --workdir already holds them."""
    from transformers import DepthAnythingConfig, GroundingDinoConfig, Sam2Config

    torch.manual_seed(0)
    builders: dict[str, Callable[[Path], None]] = {
        # transformers' defaults are these checkpoints' architectures.
        "detector": lambda p: save_detector(p, GroundingDinoConfig(), 800, 1333),
        "segmenter": lambda p: save_segmenter(p, Sam2Config()),
        "depth": lambda p: save_depth(p, DepthAnythingConfig(), 518),
    }
    for role, build in builders.items():
        out = workdir / role
        if (out / SMOKE_MARKER).is_file():
            continue
        t = time.perf_counter()
        out.mkdir(parents=True, exist_ok=True)
        build(out)
        (out / SMOKE_MARKER).write_text(marker(role, 0))  # type: ignore[arg-type]
        print(f"built {role} in {time.perf_counter() - t:.1f} s")


def make_frames(n: int, h: int, w: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w]
    frames = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        base = (xx * 255 / w * 0.5 + yy * 255 / h * 0.5).astype(np.float32)
        img = np.stack([base, base[::-1], np.full_like(base, 90)], -1)
        img += rng.normal(0, 12, img.shape)
        cy, cx = rng.integers(h // 4, 3 * h // 4), rng.integers(w // 4, 3 * w // 4)
        img[(yy - cy) ** 2 + (xx - cx) ** 2 < (h // 6) ** 2] = (220, 210, 180)
        frames[i] = img.clip(0, 255).astype(np.uint8)
    return frames


def timed(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--size", default="256x256", help="frame HxW (default 256x256)")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--boxes", type=int, default=4, help="boxes per frame for SAM2")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--device", default="auto")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "s2-bench-models")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    import transformers

    transformers.utils.logging.disable_progress_bar()
    transformers.utils.logging.set_verbosity_error()

    build_models(args.workdir)
    h, w = (int(v) for v in args.size.split("x"))
    frames = make_frames(args.frames, h, w)
    segment = SegmentConfig(
        box_threshold=0.0,
        max_detections=args.boxes,
        detector_size=512,
        batch_size=args.batch,
        device=args.device,
    )
    depth_cfg = DepthConfig(batch_size=args.batch, device=args.device)
    enc = SpatialSemanticEncoder(ModelsConfig(dir=str(args.workdir)), segment, depth_cfg)
    dino, sam, depth = enc.detector, enc.segmenter, enc.depth_model
    dev = sam.device
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    enc.masks(frames[:1], PROMPT)  # warm-up
    enc.depth(frames[:1])

    # Inputs of the bare passes, prepared outside the timed region.
    prompt = Prompt.parse(PROMPT)
    batches = [frames[s : s + args.batch] for s in range(0, len(frames), args.batch)]
    dino_in = [
        {
            k: v.to(dino.device)
            for k, v in dino.processor(
                images=list(b), text=[prompt.text] * len(b), return_tensors="pt"
            ).items()
        }
        for b in batches
    ]
    sam_in = [sam.preprocess(frames_nchw(b, dev)) for b in batches]
    result = enc.masks(frames, PROMPT)
    box_in = []
    for s, b in zip(range(0, len(frames), args.batch), batches, strict=True):
        boxes = torch.from_numpy(result.boxes[s : s + len(b)].reshape(-1, 4)).to(dev)
        index = torch.arange(len(b), device=dev).repeat_interleave(args.boxes)
        box_in.append((index, sam.scale_boxes(boxes, (h, w))))
    depth_in = [depth.preprocess(b) for b in batches]

    def bare_depth() -> None:
        for px in depth_in:
            depth.forward(px)
        sync()

    split = {"grounding dino": 0.0, "sam2 image encoder": 0.0, "sam2 mask decoder": 0.0}

    @torch.inference_mode()
    def bare_segment() -> None:
        for enc_in, px, (index, boxes) in zip(dino_in, sam_in, box_in, strict=True):
            t0 = time.perf_counter()
            dino.model(**enc_in)
            sync()
            t1 = time.perf_counter()
            embeddings = sam.embed_pixels(px)
            sync()
            t2 = time.perf_counter()
            with sam.amp_context():
                sam.model(
                    image_embeddings=[e[index] for e in embeddings],
                    input_boxes=boxes[:, None],
                    multimask_output=False,
                )
            sync()
            t3 = time.perf_counter()
            split["grounding dino"] += t1 - t0
            split["sam2 image encoder"] += t2 - t1
            split["sam2 mask decoder"] += t3 - t2

    best: dict[str, float] = {}
    runs: list[tuple[str, Callable[[], object]]] = [
        ("depth bare", bare_depth),
        ("depth wrapper", lambda: enc.depth(frames)),
        ("segment bare", bare_segment),
        ("segment wrapper", lambda: enc.masks(frames, PROMPT)),
    ]
    for r in range(args.repeat):
        pairs = [runs[0:2], runs[2:4]]
        for name, fn in [run for pair in pairs for run in (pair if r % 2 == 0 else pair[::-1])]:
            if name == "segment bare":
                split.update(dict.fromkeys(split, 0.0))
            best[name] = min(best.get(name, float("inf")), timed(fn))

    n = len(frames)
    print(
        f"{n} frames {h}x{w}, batch {args.batch}, {args.boxes} boxes/frame, "
        f"{args.threads} threads, device {dev}, best of {args.repeat}"
    )
    for name, secs in best.items():
        print(f"  {name:<16} {secs:7.2f} s  {n / secs:6.3f} frames/s")
    seg = sum(split.values())
    print("segmentation time, bare, last run:")  # the split of the last bare run
    for name, secs in split.items():
        print(f"  {name:<19} {secs:7.2f} s  {100 * secs / seg:5.1f} %")
    print(f"  wrapper overhead    {best['segment wrapper'] - best['segment bare']:7.2f} s")
    print(f"ratio depth wrapper/bare frames/s: {best['depth bare'] / best['depth wrapper']:.3f}")
    print(
        "ratio segmentation wrapper/bare frames/s: "
        f"{best['segment bare'] / best['segment wrapper']:.3f}"
    )


if __name__ == "__main__":
    main()
