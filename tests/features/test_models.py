"""pipeline.models on tiny random models: loading, errors, and parity with transformers' classes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.config import ModelRef, ModelsConfig
from pipeline.errors import ConfigError, ModelError
from pipeline.features.models.depth import DepthAnything
from pipeline.features.models.grounded_sam2 import (
    GroundingDino,
    Sam2,
    frames_nchw,
    resize_uint8_bilinear,
)
from pipeline.features.models.loading import SMOKE_MARKER, resolve, resolve_device, weights_sha256
from pipeline.features.models.tiny import (
    DEPTH_SIZE,
    DINO_SIZE,
    SAM2_SIZE,
    save_segmenter,
    tiny_segmenter_config,
    write_tiny_models,
)
from pipeline.prompt import Prompt

CPU = torch.device("cpu")
PROMPT = "rice. bowl."


@pytest.fixture(scope="module")
def models(tiny: Path) -> ModelsConfig:
    return ModelsConfig(dir=str(tiny))


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    rng = np.random.default_rng(7)
    f = rng.integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    f[1, 10:30, 20:50] = (200, 180, 40)  # some structure, not only noise
    return f


def test_tiny_models_are_marked_and_resolve(tiny: Path, models: ModelsConfig) -> None:
    for role in ("detector", "segmenter", "depth"):
        assert (tiny / role / SMOKE_MARKER).is_file()
        r = resolve(models, role)
        assert r.smoke and r.path == tiny / role and r.revision is None
    assert len(weights_sha256(tiny / "depth")) == 64


def test_tiny_models_are_deterministic(tiny: Path, tmp_path: Path) -> None:
    write_tiny_models(tmp_path)
    for role in ("detector", "segmenter", "depth"):
        assert weights_sha256(tmp_path / role) == weights_sha256(tiny / role)
    with pytest.raises(ModelError, match="--force"):
        write_tiny_models(tmp_path)


def test_missing_model_dir_names_model_and_command(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"detector.*does not exist.*s2 models download"):
        resolve(ModelsConfig(dir=str(tmp_path / "nope")), "detector")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelError, match=r"no config\.json.*s2 models download"):
        resolve(ModelsConfig(depth=ModelRef(str(tmp_path / "empty"))), "depth")


def test_missing_relative_models_dir_is_a_directory_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # `--models-dir nope` / `models: {dir: nope}`, relative
    with pytest.raises(ModelError, match=r"detector model directory nope/detector does not exist"):
        resolve(ModelsConfig(dir="nope"), "detector")


def test_model_not_in_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    refs = ModelsConfig(segmenter=ModelRef("nobody/no-such-model", "v1"))
    with pytest.raises(ModelError, match=r"nobody/no-such-model@v1.*s2 models download"):
        resolve(refs, "segmenter")


def test_corrupt_weights_give_model_error(tiny: Path, tmp_path: Path) -> None:
    for role, cls in (("detector", GroundingDino), ("segmenter", Sam2), ("depth", DepthAnything)):
        broken = tmp_path / role
        shutil.copytree(tiny / role, broken)
        (broken / "model.safetensors").write_bytes(b"not a safetensors file")
        with pytest.raises(ModelError, match=rf"{role} model .*corrupt.*s2 models download"):
            cls(resolve(ModelsConfig(dir=str(tmp_path)), role), CPU)
    (tmp_path / "depth" / "model.safetensors").unlink()
    with pytest.raises(ModelError, match="no weights"):
        resolve(ModelsConfig(dir=str(tmp_path)), "depth")


def test_resolve_device() -> None:
    assert resolve_device("cpu") == CPU
    if not torch.cuda.is_available():
        assert resolve_device("auto") == CPU
        with pytest.raises(ModelError, match="CUDA is not available"):
            resolve_device("cuda")
    with pytest.raises(ModelError, match="not a torch device"):
        resolve_device("gpu please")


@pytest.mark.parametrize(
    ("prompt", "expected"),
    [
        ("rice. bowl.", "rice. bowl."),
        ("Rice. Bowl", "rice. bowl."),
        ("  Microwave   Button .soda can..", "microwave button. soda can."),
        (["Mug", "door "], "mug. door."),
        ("Knob", "knob."),
    ],
)
def test_a_prompt_is_parsed_once_by_one_rule(prompt: str | list[str], expected: str) -> None:
    parsed = Prompt.parse(prompt)
    assert parsed.text == expected and str(parsed) == expected
    assert Prompt.parse(expected) == parsed and Prompt.parse(parsed) is parsed
    assert list(parsed.classes) == expected[:-1].split(". ")


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (" . ", "must name a class"),
        ("", "must name a class"),
        (None, "must name a class"),
        (["a.b"], "contains '.', which separates classes"),
        (". ".join(["granule"] * 40), "characters long; the detector's text encoder takes"),
    ],
)
def test_bad_prompts_are_one_line_errors_naming_where(bad: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as err:
        Prompt.parse(bad, "variants.v.prompt")
    assert str(err.value).startswith("variants.v.prompt") and "\n" not in str(err.value)


def _dino_reference(tiny: Path, frame: np.ndarray, box_t: float, text_t: float) -> dict:
    """transformers' own processor, model and post-processing, one image."""
    from transformers import AutoTokenizer, GroundingDinoForObjectDetection
    from transformers.models.grounding_dino.image_processing_pil_grounding_dino import (
        GroundingDinoImageProcessorPil,
    )
    from transformers.models.grounding_dino.processing_grounding_dino import (
        GroundingDinoProcessor,
    )

    path = tiny / "detector"
    proc = GroundingDinoProcessor(
        GroundingDinoImageProcessorPil.from_pretrained(path), AutoTokenizer.from_pretrained(path)
    )
    model = GroundingDinoForObjectDetection.from_pretrained(path).eval()
    inputs = proc(images=frame, text=PROMPT, return_tensors="pt")
    with torch.inference_mode():
        out = model(**inputs)
    return proc.post_process_grounded_object_detection(
        out, inputs.input_ids, box_t, text_t, target_sizes=[frame.shape[:2]]
    )[0]


@pytest.mark.parametrize("box_t", [0.35, 0.0])
def test_grounding_dino_batched_equals_transformers(
    tiny: Path, models: ModelsConfig, frames: np.ndarray, box_t: float
) -> None:
    dino = GroundingDino(resolve(models, "detector"), CPU)
    dets = dino.detect(frames, Prompt.parse(PROMPT), box_t, 0.25, max_detections=1000)
    for frame, det in zip(frames, dets, strict=True):
        ref = _dino_reference(tiny, frame, box_t, 0.25)
        order = torch.argsort(ref["scores"], descending=True, stable=True)
        assert len(det) == len(order)
        np.testing.assert_allclose(det.scores, ref["scores"][order].numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(det.boxes, ref["boxes"][order].numpy(), rtol=1e-4, atol=1e-3)
        assert det.phrases == [ref["text_labels"][i] for i in order.tolist()]
    # the cap keeps the best K
    capped = dino.detect(frames, Prompt.parse(PROMPT), box_t, 0.25, max_detections=3)
    for full, top in zip(dets, capped, strict=True):
        np.testing.assert_array_equal(top.scores, full.scores[:3])


def test_grounding_dino_labels_follow_class_tokens(models: ModelsConfig) -> None:
    dino = GroundingDino(resolve(models, "detector"), CPU)
    ids = dino.processor.tokenizer("rice. soda can.")["input_ids"]
    spans = dino.class_spans(ids, 2)
    tokens = dino.processor.tokenizer.convert_ids_to_tokens(ids)
    assert ["".join(tokens[i] for i in s).replace("##", "") for s in spans] == ["rice", "sodacan"]
    p = torch.zeros(3, 64)
    p[0, spans[1][0]] = 0.9  # soda can
    p[1, spans[0][0]] = 0.5  # rice
    p[2, spans[0][0]] = 0.1  # below the text threshold: no class
    assert GroundingDino._labels(p, spans, 0.25).tolist() == [1, 0, -1]


def test_sam2_resize_rounds_like_torchvision_float_path() -> None:
    img = torch.randint(0, 256, (2, 3, 37, 53), dtype=torch.uint8)
    out = resize_uint8_bilinear(img, (64, 64))
    ref = F.interpolate(img.float(), (64, 64), mode="bilinear", antialias=True).round()
    assert out.dtype == torch.uint8 and out.shape == (2, 3, 64, 64)
    assert (out.float() - ref).abs().max() <= 1  # native uint8 path may differ by one level
    assert resize_uint8_bilinear(img, (37, 53)) is img


def test_sam2_batched_equals_model_image_by_image(models: ModelsConfig, frames: np.ndarray) -> None:
    """Boxes of different counts per frame through one batch equal Sam2Model per image."""
    sam = Sam2(resolve(models, "segmenter"), CPU, decode_batch=3)
    rng = np.random.default_rng(1)
    boxes = []
    for n in (2, 0, 5):
        xy = rng.uniform(0, 40, (n, 2))
        wh = rng.uniform(4, 24, (n, 2))
        boxes.append(np.concatenate([xy, xy + wh], axis=1).astype(np.float32))
    batched = sam.segment(frames, boxes)
    hw = frames.shape[1:3]
    for frame, b, got in zip(frames, boxes, batched, strict=True):
        assert got.shape == (len(b), *hw)
        if not len(b):
            continue
        pixel_values = sam.preprocess(frames_nchw(frame[None], CPU))
        with torch.inference_mode():
            out = sam.model(
                pixel_values=pixel_values,
                input_boxes=sam.scale_boxes(torch.from_numpy(b), hw)[None],
                multimask_output=False,
            )
        ref = F.interpolate(out.pred_masks[0], hw, mode="bilinear", align_corners=False)[:, 0]
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4)
        assert torch.equal(got > 0, ref > 0)


def test_sam2_matches_transformers_processor_where_torchvision_exists(
    tiny: Path, models: ModelsConfig, frames: np.ndarray
) -> None:
    pytest.importorskip("torchvision")
    from transformers import Sam2Processor

    proc = Sam2Processor.from_pretrained(tiny / "segmenter")
    sam = Sam2(resolve(models, "segmenter"), CPU)
    boxes = [[[5.0, 6.0, 30.0, 40.0], [0.0, 0.0, 63.0, 47.0]]]
    inputs = proc(images=frames[0], input_boxes=boxes, return_tensors="pt")
    ours = sam.preprocess(frames_nchw(frames[:1], CPU))
    torch.testing.assert_close(ours, inputs["pixel_values"], rtol=0, atol=0)
    scaled = sam.scale_boxes(torch.tensor(boxes[0]), frames.shape[1:3])
    torch.testing.assert_close(scaled, inputs["input_boxes"][0], rtol=0, atol=0)
    with torch.inference_mode():
        out = sam.model(**inputs, multimask_output=False)
    ref = proc.post_process_masks(out.pred_masks, inputs["original_sizes"])[0][:, 0]
    got = sam.segment(frames[:1], [np.asarray(boxes[0], np.float32)])[0]
    assert torch.equal(got > 0, ref)


@pytest.mark.slow
def test_input_sizes_are_the_saved_configs(
    models: ModelsConfig, frames: np.ndarray, tmp_path: Path
) -> None:
    """Each model's input size is what its saved config says (the smoke models' small sides
    here; 800 / 1024 / 518 for real weights), never a constant of pipeline.features.models."""
    hw = frames.shape[1:3]  # 48 x 64
    dino = GroundingDino(resolve(models, "detector"), CPU)
    enc = dino.processor(images=list(frames), text=[PROMPT] * 3, return_tensors="pt")
    assert enc["pixel_values"].shape[-2:] == (DINO_SIZE, round(DINO_SIZE * 64 / 48))
    sized = GroundingDino(resolve(models, "detector"), CPU, shortest_edge=96)  # detector_size
    enc = sized.processor(images=list(frames[:1]), text=[PROMPT], return_tensors="pt")
    assert enc["pixel_values"].shape[-2:] == (96, 128)
    one = dino.detect(frames[:1], Prompt.parse(PROMPT), 0.0, 0.25, 4)
    assert len(one) == 1  # one frame: no 1x1 failure
    depth = DepthAnything(resolve(models, "depth"), CPU)
    side = depth.preprocess(frames).shape[-2:]
    assert min(side) == DEPTH_SIZE and side[0] % 14 == side[1] % 14 == 0
    assert Sam2(resolve(models, "segmenter"), CPU).size == (SAM2_SIZE, SAM2_SIZE)

    other = tmp_path / "segmenter"  # a SAM2 of twice the side: read from its config
    torch.manual_seed(0)
    save_segmenter(other, tiny_segmenter_config(2 * SAM2_SIZE))
    ref = ModelsConfig(segmenter=ModelRef(str(other)))
    sam = Sam2(resolve(ref, "segmenter"), CPU)
    assert sam.size == (2 * SAM2_SIZE, 2 * SAM2_SIZE)
    assert sam.preprocess(frames_nchw(frames, CPU)).shape == (3, 3, *sam.size)
    box = torch.tensor([[0.0, 0.0, 64.0, 48.0]])
    torch.testing.assert_close(sam.scale_boxes(box, hw), torch.tensor([[0.0, 0.0, *sam.size]]))
    masks = sam.segment(frames[:1], [box.numpy()])
    assert masks[0].shape == (1, *hw)  # low-res logits upsampled to the frame
    cfg = json.loads((other / "preprocessor_config.json").read_text())
    cfg["size"] = {"height": SAM2_SIZE, "width": SAM2_SIZE}
    (other / "preprocessor_config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelError, match=rf"size \({SAM2_SIZE}, {SAM2_SIZE}\) does not match"):
        Sam2(resolve(ref, "segmenter"), CPU)


def test_depth_batched_equals_transformers(
    tiny: Path, models: ModelsConfig, frames: np.ndarray
) -> None:
    from transformers import DepthAnythingForDepthEstimation
    from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

    depth = DepthAnything(resolve(models, "depth"), CPU)
    got = depth.predict(frames)
    assert got.shape == frames.shape[:3] and got.dtype == torch.float32
    proc = DPTImageProcessorPil.from_pretrained(tiny / "depth")
    model = DepthAnythingForDepthEstimation.from_pretrained(tiny / "depth").eval()
    for frame, d in zip(frames, got, strict=True):
        inputs = proc(images=frame, return_tensors="pt")
        with torch.inference_mode():
            out = model(**inputs)
        ref = proc.post_process_depth_estimation(out, target_sizes=[frame.shape[:2]])[0]
        ref = ref["predicted_depth"]
        scale = float(ref.abs().max())
        torch.testing.assert_close(d, ref, rtol=1e-4, atol=1e-5 * scale)
