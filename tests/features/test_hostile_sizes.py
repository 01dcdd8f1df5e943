"""Numbers that size what the models allocate, and prompts longer than the text encoder takes.

Sizes: every bounded key that sizes a model or its buffers (the trainer's U-Net and ResNet
widths and their counts, the embedding, groups and kernel, batch sizes, Grounding DINO's
detections and input edge, the tiny models' seed), generated past each end of its range, run
as the real command that reads it (`s2 variant list`, `s2 features`, `s2 models tiny`): one
line naming the key and its range, before anything is allocated or written.

Prompts: generated prompts whose tokens exceed the smoke detector's limit (64, from its own
config) and a few that fit, through `s2 features` and `s2 segment`; the count a refusal names is
the one the model's tokenizer gives.
"""

from __future__ import annotations

import dataclasses
import re
import string
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from PIL import Image

from pipeline.config import (
    DepthConfig,
    ExperimentConfig,
    SegmentConfig,
    TinyModelsConfig,
)
from pipeline.prompt import MAX_CHARS, Prompt
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from tests.conftest import hdf5_source
from tests.fuzz import Pool, Tally, cli_job, verdict

EXPERIMENT_KEYS = (
    "down_dims",
    "resnet_widths",
    "step_embed_dim",
    "n_groups",
    "kernel_size",
    "batch_size",
    "horizon",
)


def _range(cls: type, key: str) -> tuple[Any, Any]:
    field = {f.name: f for f in dataclasses.fields(cls)}[key]
    return field.metadata["range"]


def _outside(low: int, high: int, rng: np.random.Generator) -> list[int]:
    return [high + 1, high + int(rng.integers(2, 10**9)), 10**15, low - 1]


def _experiment_params(key: str, value: Any) -> dict[str, Any]:
    return {
        "sources": {"s": {"kind": "hdf5", "path": "s.hdf5"}},
        "variants": {"v": {"source": "s", "prompt": "rice."}},
        "experiments": {"e": {"variant": "v", "train": {key: value}, "eval": {}}},
    }


def test_model_sizes_out_of_range(fuzz_pool: Pool, tiny: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    image = tmp_path / "frame.png"
    Image.fromarray(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)).save(image)
    jobs: dict[str, tuple[dict[str, Any], str, Path | None]] = {}  # job, expected text, output
    for key in EXPERIMENT_KEYS:
        low, high = _range(ExperimentConfig, key)
        for i, value in enumerate(_outside(low, high, rng)):
            listed = key in ("down_dims", "resnet_widths")
            params = tmp_path / f"exp-{key}-{i}.yaml"
            params.write_text(yaml.safe_dump(_experiment_params(key, [value] if listed else value)))
            each = "each value must be" if listed else "it must be"
            jobs[f"{key}{i}"] = (
                cli_job("variant", "list", "--params", params),
                f"experiments.e.train.{key} is {[value] if listed else value}; {each} between "
                f"{low} and {high}",
                None,
            )
        if key in ("down_dims", "resnet_widths"):  # too many levels
            params = tmp_path / f"exp-{key}-levels.yaml"
            params.write_text(yaml.safe_dump(_experiment_params(key, [16 * 8] * 9)))
            jobs[f"{key}-levels"] = (
                cli_job("variant", "list", "--params", params),
                f"experiments.e.train.{key} has 9 values; it takes 0 to 8",
                None,
            )
    sections = [
        (SegmentConfig, "segment", "max_detections"),
        (SegmentConfig, "segment", "detector_size"),
        (SegmentConfig, "segment", "batch_size"),
        (DepthConfig, "depth", "batch_size"),
    ]
    for cls, section, key in sections:
        low, high = _range(cls, key)
        for i, value in enumerate(_outside(low, high, rng)):
            params = tmp_path / f"{section}-{key}-{i}.yaml"
            params.write_text(yaml.safe_dump({section: {key: value}}))
            out = tmp_path / f"{section}-{key}-{i}" / "look.png"
            out.parent.mkdir()
            argv = ["features", image, "--prompt", "rice.", "--out", out, "--params", params]
            jobs[f"{section}.{key}{i}"] = (
                cli_job(*argv, "--models-dir", tiny),
                f"{section}.{key} is {value}; it must be between {low} and {high}",
                out,
            )
    low, high = _range(TinyModelsConfig, "seed")
    for i, value in enumerate([*_outside(low, high, rng), 2**64, -(2**63)]):
        out = tmp_path / f"tiny{i}" / "models"
        jobs[f"tiny-seed{i}"] = (
            cli_job("models", "tiny", out, "--seed", value),
            f"--seed is {value}; it must be between {low} and {high}",
            out,
        )
    results = fuzz_pool.map([job for job, _, _ in jobs.values()])
    tally = Tally("sizes")
    for (name, (_, want, out)), result in zip(jobs.items(), results, strict=True):
        got = verdict(result, out)
        if got == "refused" and want not in result["stderr"].strip().splitlines()[-1]:
            got = "bad exit"
        tally.add(name, got, result)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] == len(jobs) >= 50


def _prompts(rng: np.random.Generator) -> dict[str, str]:
    """Prompts past the smoke detector's 64 tokens in many ways, and a few that fit."""
    letters = string.ascii_lowercase

    def word(n: int) -> str:
        return "".join(rng.choice(list(letters), n))

    out: dict[str, str] = {}
    for i in range(8):  # many short classes
        out[f"classes{i}"] = ". ".join(word(int(rng.integers(2, 6))) for _ in range(18 + 2 * i))
    for i in range(6):  # a few long words: one token per letter in the smoke vocabulary
        out[f"words{i}"] = ". ".join(word(int(rng.integers(25, 40))) for _ in range(2 + i % 3))
    out["digits"] = " ".join(str(int(rng.integers(10**6, 10**7))) for _ in range(10))
    out["punctuation"] = ". ".join(["a-b-c-d-e-f"] * 8)
    out["unicode"] = ". ".join(["bowl🙂", "schüssel", "碗碗碗碗"] * 5)
    out["cjk"] = "米" * 70
    out["over_chars"] = ". ".join(word(9) for _ in range(30))  # past MAX_CHARS too
    out["at_limit_plus_one"] = word(63)  # [CLS] + 63 letters + '.' + [SEP] = 66
    out["fits_short"] = "rice. bowl."
    out["fits_long"] = word(60)  # [CLS] + 60 + '.' + [SEP] = 63
    out["fits_classes"] = ". ".join(word(3) for _ in range(10))
    return out


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("prompts")
    src = write_sample_hdf5(root / "s.hdf5", demos=1, seed=2, frames=3)
    import_hdf5(hdf5_source(src, cameras=["robot0_eye_in_hand_image"]), root / "imported.zarr")
    return root / "imported.zarr"


@pytest.mark.slow  # ~30 commands that load the smoke models
def test_prompts_longer_than_the_text_encoder(
    fuzz_pool: Pool, tiny: Path, imported: Path, tmp_path: Path
) -> None:
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(str(tiny / "detector"))
    limit = 64  # the smoke detector's config: max_text_len and position embeddings
    prompts = _prompts(np.random.default_rng(11))
    image = tmp_path / "frame.png"
    Image.fromarray(np.full((48, 64, 3), 128, np.uint8)).save(image)
    jobs, outs = [], []
    for name, prompt in prompts.items():
        out = tmp_path / name / "look.png"
        out.parent.mkdir()
        jobs.append(
            cli_job("features", image, "--prompt", prompt, "--out", out, "--models-dir", tiny)
        )
        outs.append(out)
    for name in ("classes0", "words0", "fits_short"):  # the stage: refused by its driver
        out = tmp_path / f"segment-{name}" / "mask.zarr"
        out.parent.mkdir()
        argv = ["segment", imported, out, "--prompt", prompts[name], "--models-dir", tiny]
        jobs.append(cli_job(*argv, "--local"))
        outs.append(out)
    names = [*prompts, "segment classes0", "segment words0", "segment fits_short"]
    results = fuzz_pool.map(jobs, timeout=120)
    tally = Tally("prompts")
    for name, out, result in zip(names, outs, results, strict=True):
        parts = (
            re.sub(r"\s+", " ", c).strip().lower() for c in prompts[name.split()[-1]].split(".")
        )
        text = Prompt(tuple(c for c in parts if c)).text  # as parsed, without its bound
        count = len(tokenizer(text)["input_ids"])
        got = verdict(result, out)
        if len(text) > MAX_CHARS:
            want = f"is {len(text)} characters long; the detector's text encoder takes at most"
        elif count > limit:
            want = f"is {count} tokens for the detector's text encoder ({tiny / 'detector'}), "
            want += f"which takes at most {limit}: name fewer or shorter classes"
        else:
            want = ""
        if want and got == "refused" and want not in result["stderr"].splitlines()[-1]:
            got = "bad exit"
        if not want and got == "imported" and not out.exists():
            got = "bad exit"
        if (got == "refused") != bool(want):
            got = "wrong verdict" if got in ("refused", "imported") else got
        tally.add(name, got, result)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 21 and tally.counts["exact imports"] >= 4


def test_the_limit_is_the_models_own() -> None:
    """The least of max_text_len, the text encoder's positions and the tokenizer's length: the
    real Grounding DINO's config (256, BERT's 512, a tokenizer of 512) gives 256."""
    from types import SimpleNamespace

    from transformers import GroundingDinoConfig

    from pipeline.features.models.grounded_sam2 import text_limit

    real = GroundingDinoConfig()  # transformers' defaults are the published model's
    assert (real.max_text_len, real.text_config.max_position_embeddings) == (256, 512)
    assert text_limit(real, SimpleNamespace(model_max_length=512)) == 256
    assert text_limit(real, SimpleNamespace(model_max_length=int(1e30))) == 256  # unset
    assert text_limit(real, SimpleNamespace(model_max_length=128)) == 128
