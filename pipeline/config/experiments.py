"""An experiment: its typed, flat `ExperimentConfig` and where each key sits in params.yaml.

In params.yaml an experiment is nested by the stage that reads a key, because DVC tracks whole
dicts: `experiments.<name>.train` (train@ lists it) and `.eval` (evaluate@ lists it), beside
`variant` (both list it). Each dict holds only what differs from the defaults here, so an
experiment is a few lines, editing an evaluation key never retrains, and DVC still sees every
change (a key added, edited or removed changes its dict). The trainer reads the flat
dataclass; each field's `stage` metadata says which dict holds it (`SECTIONS`), and a field
without one (`variant`, `device`) sits at the experiment's top level.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from pipeline.errors import ConfigError

Obs = Literal["mask", "depth", "rgb"]
OBS_MODES = (["mask", "depth"], ["mask"], ["depth"], ["rgb"])  # S², Semantic, Spatial, RGB
TRAIN: dict[str, Any] = {"stage": "train"}  # field metadata: the stage that reads the key
EVALUATE: dict[str, Any] = {"stage": "evaluate"}
SECTIONS = {"train": "train", "evaluate": "eval"}  # stage -> the dict of its keys


@dataclass(frozen=True)
class ExperimentConfig:
    """A policy trained on a variant (train@<name>) and evaluated offline (evaluate@<name>).

    `obs` picks the image channels: `[mask, depth]` is S²-Diffusion, `[mask]` Semantic- and
    `[depth]` Spatial-Diffusion (channels of the variant's assembled dataset), `[rgb]` the RGB
    diffusion policy (the camera of the variant's imported store). The defaults are the paper's
    recipe with diffusion_policy's CNN sizes (params.yaml's sample sets shorter ones). Each
    key's `stage` metadata says which stage reads it, hence where it is written.
    """

    variant: str  # top level: both stages list it
    obs: list[Obs] = field(default_factory=lambda: ["mask", "depth"], metadata=TRAIN)
    eval_on: list[str] = field(default_factory=list, metadata=EVALUATE)  # other variants
    camera: str | None = field(default=None, metadata=TRAIN)  # None: the store's first camera
    lowdim: list[str] | None = field(default=None, metadata=TRAIN)  # None: every low-dim array
    horizon: int = field(default=16, metadata={**TRAIN, "range": (2, 1024)})
    n_obs_steps: int = field(default=2, metadata={**TRAIN, "range": (1, 64)})
    n_action_steps: int = field(default=8, metadata={**TRAIN, "range": (1, 1024)})
    val_ratio: float = field(default=0.1, metadata={**TRAIN, "range": (0.0, 0.9)})
    seed: int = field(default=0, metadata={**TRAIN, "range": (0, 2**31 - 1)})
    steps: int = field(default=50000, metadata={**TRAIN, "range": (1, None)})
    batch_size: int = field(default=64, metadata={**TRAIN, "range": (1, 65536)})
    lr: float = field(default=1e-4, metadata={**TRAIN, "range": (0.0, 1.0)})
    warmup_steps: int = field(default=500, metadata={**TRAIN, "range": (0, None)})
    # The widths bound the U-Net's and the ResNet's memory (weights grow as width squared): a
    # typo such as 1e9 would ask the allocator for petabytes.
    down_dims: list[int] = field(
        default_factory=lambda: [256, 512, 1024],
        metadata={**TRAIN, "range": (1, 4096), "length": (0, 8)},
    )
    kernel_size: int = field(default=5, metadata={**TRAIN, "range": (1, 31)})
    n_groups: int = field(default=8, metadata={**TRAIN, "range": (1, 1024)})
    step_embed_dim: int = field(default=128, metadata={**TRAIN, "range": (2, 4096)})
    image_size: list[int] | None = field(default=None, metadata=TRAIN)  # [H, W]; None: stored
    crop: float = field(default=0.9, metadata={**TRAIN, "range": (0.1, 1.0)})  # side fraction
    # Image features: spatial-softmax keypoints (diffusion_policy's image encoder) or the
    # average over positions (torchvision's resnet18 head); see trainer/model.py.
    pool: Literal["keypoints", "avg"] = field(default="keypoints", metadata=TRAIN)
    # The image encoder's stages (two basic blocks each): ResNet-18 by default; fewer, narrower
    # stages keep a finer feature map on small images at a fraction of the cost.
    resnet_widths: list[int] = field(
        default_factory=lambda: [64, 128, 256, 512],
        metadata={**TRAIN, "range": (16, 2048), "length": (0, 8)},
    )
    inference_steps: int = field(default=16, metadata={**EVALUATE, "range": (1, 100)})
    eval_windows: int | None = field(default=256, metadata={**EVALUATE, "range": (1, None)})
    device: str = "auto"  # top level, where not what: no stage lists it (auto: CUDA if present)
    # torch threads for training and evaluation on the CPU; None: measured as it runs
    # (pipeline.execution.threads.ThreadGovernor); a number pins it (bit-exact reruns).
    threads: int | None = field(default=None, metadata={"range": (1, 1024)})


WHERE = ("device", "threads")  # top-level keys that say where and how, not what is trained


HOME: dict[str, str | None] = {
    f.name: SECTIONS[f.metadata["stage"]] if "stage" in f.metadata else None
    for f in dataclasses.fields(ExperimentConfig)
}  # each key's dict below `experiments.<name>` ("train", "eval"); None: the top level


def experiment_key(key: str) -> str:
    """`key`'s path below `experiments.<name>`: `steps` -> `train.steps`, `variant` as is."""
    section = HOME[key]
    return f"{section}.{key}" if section else key


def section_keys(section: str | None) -> list[str]:
    """The fields written in `section` ("train", "eval"; None: the top level), in order."""
    return [k for k, s in HOME.items() if s == section]


def experiment_keys(stage: str) -> list[str]:
    """The `experiments.<name>.*` keys `stage` ("train" or "evaluate") lists in dvc.yaml: the
    variant and its own dict (DVC needs each listed key present in params.yaml)."""
    return ["variant", SECTIONS[stage]]


def nest_experiment(flat: Mapping[str, Any]) -> dict[str, Any]:
    """params.yaml's shape of an experiment given as flat keys (`{"variant": .., "steps": ..}`):
    each key moved into its dict; `train` and `eval` always present, as DVC needs them (an
    unknown key stays at the top level, where parsing names it)."""
    out: dict[str, Any] = {k: v for k, v in flat.items() if HOME.get(k) is None}
    for section in SECTIONS.values():
        out[section] = {k: v for k, v in flat.items() if HOME.get(k) == section}
    return out


def check_experiment(exp: ExperimentConfig, where: str) -> ExperimentConfig:
    """What field ranges cannot say: a known channel set, shapes the U-Net can take."""
    at = f"{where}.train"  # every key checked here trains
    if exp.obs not in OBS_MODES:
        modes = ", ".join(str(m).replace("'", "") for m in OBS_MODES)
        raise ConfigError(f"{at}.obs is {exp.obs}; it must be one of {modes}")
    if exp.n_obs_steps > exp.horizon or exp.n_obs_steps - 1 + exp.n_action_steps > exp.horizon:
        raise ConfigError(
            f"{at}: n_obs_steps - 1 + n_action_steps ({exp.n_obs_steps - 1} + "
            f"{exp.n_action_steps}) must not exceed horizon ({exp.horizon})"
        )
    if not exp.resnet_widths or any(w < 16 or w % 16 for w in exp.resnet_widths):
        raise ConfigError(
            f"{at}.resnet_widths is {exp.resnet_widths}; it needs at least one stage, each "
            "width a multiple of 16 (GroupNorm takes groups of 16 channels)"
        )
    if not exp.down_dims or any(d < 1 or d % exp.n_groups for d in exp.down_dims):
        raise ConfigError(
            f"{at}.down_dims is {exp.down_dims}; it needs at least one width, each a "
            f"multiple of n_groups ({exp.n_groups})"
        )
    if exp.horizon % 2 ** (len(exp.down_dims) - 1):
        raise ConfigError(
            f"{at}.horizon ({exp.horizon}) must be divisible by 2^(len(down_dims) - 1) = "
            f"{2 ** (len(exp.down_dims) - 1)}: the U-Net halves it at each level but the last"
        )
    if exp.image_size is not None and (
        len(exp.image_size) != 2 or min(exp.image_size) < 8 or max(exp.image_size) > 4096
    ):
        raise ConfigError(
            f"{at}.image_size is {exp.image_size}; it must be [height, width], each 8 to "
            "4096 pixels, or null for the stored size"
        )
    if exp.kernel_size % 2 == 0 or exp.step_embed_dim % 2:
        raise ConfigError(
            f"{at}: kernel_size ({exp.kernel_size}) must be odd and step_embed_dim "
            f"({exp.step_embed_dim}) even"
        )
    return exp
