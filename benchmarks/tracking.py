"""Benchmark: segment.mode track (redetect every N) against frame, real-size architectures.

    .venv/bin/python benchmarks/tracking.py [--frames 20] [--redetect-every 10] [--boxes 2]

Random weights (no download) in the real architectures, built once into --workdir with
save_pretrained and loaded through the encoder's own loaders: Grounding DINO tiny (Swin-T +
BERT-base) at its processor's 800 px, SAM2.1 hiera-tiny (or --sam2 small) at 1024 px, the
segmenter saved as the Hub's SAM2.1 checkpoints are (a Sam2VideoModel that Sam2Model loads
too). One episode of --frames camera-like frames goes through `SpatialSemanticEncoder.masks`
(frame mode: the detector and SAM2 on every frame, in batches of --batch) and through
`pipeline.features.tracking.track` (the detector every --redetect-every frames, SAM2's video model
in between). The box threshold is 0, so every detection has exactly --boxes boxes (the objects
tracked). One torch thread by default, and times are this process's CPU seconds (with wall
seconds beside them): on a shared machine the CPU time is what the work costs, while the wall
time also counts the other processes' turns (the load average is printed before and after).
Prints the split of each mode's time, then the ratio LAST (track frames/s over frame frames/s,
from CPU time; goal >= 3). Random weights measure speed only: what tracked masks
are worth against per-frame ones needs the real weights.
"""

from __future__ import annotations

import sys
from pathlib import Path

# Run as a script, this folder is sys.path[0], where benchmarks/pipeline.py would hide the
# `pipeline` package: the repository root goes first, as in benchmarks/features.py.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import os
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch

from pipeline.config import ModelsConfig, SegmentConfig
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.models.loading import SMOKE_MARKER
from pipeline.features.models.tiny import marker, save_detector, save_segmenter
from pipeline.features.tracking import track as track_episode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from features import PROMPT, make_frames

SAM2_SMALL: dict[str, Any] = {  # hiera-small: hiera-tiny's widths, deeper third stage
    "blocks_per_stage": [1, 2, 11, 2],
    "global_attention_blocks": [7, 10, 13],
}


def build_models(workdir: Path, sam2: str) -> Path:
    """Real-size configs, random weights, under workdir (reused when already there)."""
    from transformers import GroundingDinoConfig, Sam2Config, Sam2HieraDetConfig, Sam2VisionConfig

    def segmenter(out: Path) -> None:
        extra = SAM2_SMALL if sam2 == "small" else {}
        vision = Sam2VisionConfig(backbone_config=Sam2HieraDetConfig(**extra).to_dict())
        save_segmenter(out, Sam2Config(vision_config=vision.to_dict()))

    root = workdir / f"tracking-sam2-{sam2}"
    torch.manual_seed(0)
    builders: dict[str, Callable[[Path], None]] = {
        # transformers' defaults are these checkpoints' architectures.
        "detector": lambda p: save_detector(p, GroundingDinoConfig(), 800, 1333),
        "segmenter": segmenter,
    }
    for role, build in builders.items():
        out = root / role
        if (out / SMOKE_MARKER).is_file():
            continue
        t = time.perf_counter()
        out.mkdir(parents=True, exist_ok=True)
        build(out)
        (out / SMOKE_MARKER).write_text(marker(role, 0))  # type: ignore[arg-type]
        print(f"built {role} in {time.perf_counter() - t:.1f} s", flush=True)
    return root


def instrument(obj: Any, name: str, split: dict[str, float], calls: dict[str, int]) -> None:
    """Time every call of `obj.name` into split[name]."""
    inner = getattr(obj, name)

    def timed(*args: Any, **kwargs: Any) -> Any:
        t = time.process_time()
        try:
            return inner(*args, **kwargs)
        finally:
            split[name] += time.process_time() - t
            calls[name] += 1

    setattr(obj, name, timed)


def load() -> str:
    return " ".join(f"{v:.1f}" for v in os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--size", default="256x256", help="frame HxW (default 256x256)")
    ap.add_argument(
        "--frame-frames",
        type=int,
        default=None,
        help="frames frame mode measures (default --frames): its cost a frame does not depend "
        "on the episode's length, so fewer frames give its frames/s sooner",
    )
    ap.add_argument("--redetect-every", type=int, default=10)
    ap.add_argument("--boxes", type=int, default=2, help="boxes a detection, objects tracked")
    ap.add_argument("--batch", type=int, default=8, help="frame mode's segment.batch_size")
    ap.add_argument("--sam2", choices=("tiny", "small"), default="tiny")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "s2-bench-models")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    import transformers

    transformers.utils.logging.disable_progress_bar()
    transformers.utils.logging.set_verbosity_error()

    root = build_models(args.workdir, args.sam2)
    h, w = (int(v) for v in args.size.split("x"))
    frames = make_frames(args.frames, h, w)
    base: dict[str, Any] = {"box_threshold": 0.0, "max_detections": args.boxes}
    base |= {"batch_size": args.batch, "device": args.device}
    models = ModelsConfig(dir=str(root))
    frame = SpatialSemanticEncoder(models, SegmentConfig(mode="frame", **base), None)
    track = SpatialSemanticEncoder(
        models, SegmentConfig(mode="track", redetect_every=args.redetect_every, **base), None
    )
    frame.masks(frames[:1], PROMPT)  # warm-up: models loaded, first-call costs paid
    track_episode(track, frames[:2], PROMPT)

    split: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    for enc in (frame, track):
        instrument(enc.detector, "detect", split, calls)
    instrument(frame.segmenter, "segment", split, calls)
    instrument(track.video_segmenter, "step", split, calls)  # every frame, prompted ones too

    print(f"load average before: {load()}", flush=True)
    secs: dict[str, float] = {}
    walls: dict[str, float] = {}
    parts: dict[str, dict[str, tuple[float, int]]] = {}
    detected: list[int] = []
    for mode, enc in (("frame", frame), ("track", track)):
        split.clear()
        calls.clear()
        t, wall = time.process_time(), time.perf_counter()
        if mode == "frame":
            enc.masks(frames[: args.frame_frames], PROMPT)
        else:
            detected = track_episode(enc, frames, PROMPT).detected
        secs[mode] = time.process_time() - t
        walls[mode] = time.perf_counter() - wall
        parts[mode] = {k: (split[k], calls[k]) for k in split}
        print(f"  {mode}: {secs[mode]:.1f} CPU s, {walls[mode]:.1f} s (load {load()})", flush=True)
    print(f"load average after: {load()}")

    n = len(frames)
    counts = {"frame": len(frames[: args.frame_frames]), "track": n}
    print(
        f"{n} frames {h}x{w}, {args.boxes} boxes a detection, SAM2.1 hiera-{args.sam2}, "
        f"{args.threads} thread(s), device {track.video_segmenter.device}; "
        f"track redetect_every {args.redetect_every}: detector on frames {detected}"
    )
    names = {
        "detect": "grounding dino",
        "segment": "sam2 image (encoder + decoder)",
        "step": "sam2 video (every frame)",
    }
    for mode in ("frame", "track"):
        k = counts[mode]
        print(
            f"{mode}: {k} frames {secs[mode]:7.1f} CPU s  {k / secs[mode]:7.4f} frames/s "
            f"(wall {walls[mode]:.1f} s, {k / walls[mode]:.4f} frames/s)"
        )
        for key, (s, c) in parts[mode].items():
            print(f"  {names[key]:<26} {s:7.1f} CPU s  {c:3d} calls  {100 * s / secs[mode]:5.1f} %")
    fps = {m: (counts[m] / secs[m], counts[m] / walls[m]) for m in counts}
    print(f"ratio track/frame frames/s (wall): {fps['track'][1] / fps['frame'][1]:.3f}")
    print(f"ratio track/frame frames/s (CPU): {fps['track'][0] / fps['frame'][0]:.3f}")


if __name__ == "__main__":
    main()
