"""params.yaml: the only reader of it.

Each section is one frozen dataclass. `load_params` validates the whole file up front, so a
misspelt key, a wrong type or a missing required key fails before any stage does work, with the
key's dotted path in the message. DVC tracks the same keys granularly (see dvc.yaml), so a stage
reads only its own section.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar, Union

from pipeline.errors import ConfigError, os_error_message
from pipeline.params_yaml import load_yaml

T = TypeVar("T")
NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]*")


def _cut(text: str, width: int = 60) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def _short(value: Any) -> str:
    """A value quoted in a message, cut short (a value can be pages long)."""
    return _cut(repr(value))


def check_name(name: str, what: str) -> str:
    """Names become paths (data/imported/<name>.zarr): keep them to a safe alphabet."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ConfigError(
            f"{what} name {_short(name)} is not allowed: use lower-case letters, digits, '_' "
            "and '-', starting with a letter or digit"
        )
    return name


def check_prompt(prompt: Any, where: str) -> str:
    """A prompt names classes separated by '.': `"rice. bowl."`; at least one class."""
    if not isinstance(prompt, str) or not [p for p in prompt.split(".") if p.strip()]:
        raise ConfigError(f"{where} is {_short(prompt)}; it must name a class, e.g. 'rice. bowl.'")
    return prompt


@dataclass(frozen=True)
class ModelRef:
    """A model: a Hugging Face id (with revision) or a local directory.

    `id` is read as a directory when it starts with `/`, `./`, `../` or `~`, or names an existing
    directory; otherwise it is a Hub id looked up offline in the Hugging Face cache.
    """

    id: str
    revision: str = "main"


@dataclass(frozen=True)
class ModelsConfig:
    """The three models; `dir` (e.g. what `s2 models tiny DIR` wrote) overrides all three.

    With `dir` set, the models load from `dir/detector`, `dir/segmenter` and `dir/depth`.
    """

    detector: ModelRef = ModelRef("IDEA-Research/grounding-dino-tiny")
    segmenter: ModelRef = ModelRef("facebook/sam2.1-hiera-tiny")
    depth: ModelRef = ModelRef("depth-anything/Depth-Anything-V2-Small-hf")
    dir: str | None = None


ImageCodec = Literal["lz4", "zstd", "jpegxl", "h264"]


@dataclass(frozen=True)
class StorageConfig:
    """How an import stores its camera frames (docs/storage.md; figures in benchmarks/README.md).

    `images`: `jpegxl` lossless JPEG-XL (the default: about half the raw size on camera frames);
    `zstd` Blosc zstd with bit shuffling (lossless, opens with zarr alone); `lz4` Blosc lz4
    (lossless, fastest, barely compresses noisy frames); `h264` H.264 in RGB at `crf`, lossy, for
    camera frames only: masks, depth, low-dim and actions are always stored losslessly.
    `chunk_frames`: frames per chunk (null: the layout's rule; h264 codes each chunk as one
    group of pictures).
    """

    images: ImageCodec = "jpegxl"
    crf: int = field(default=14, metadata={"range": (0, 51)})  # h264: 0 lossless .. 51 worst
    chunk_frames: int | None = field(default=None, metadata={"range": (1, 1024)})


@dataclass(frozen=True)
class Hdf5SourceConfig:
    """A robomimic / RoboCasa HDF5 file."""

    kind: Literal["hdf5"]
    path: str
    cameras: list[str] | None = None  # None: every obs/*_image key
    lowdim: list[str] | None = None  # None: every other obs/* key
    filter_key: str | None = None  # import only this mask/<key> subset
    on_nonfinite: Literal["fail", "keep"] = "fail"  # NaN / inf in actions or obs: refuse, or keep
    storage: StorageConfig = StorageConfig()  # how the camera frames are stored


@dataclass(frozen=True)
class BagSourceConfig:
    """A folder of ROS1 / ROS2 bags, one bag per episode, resampled to a fixed rate."""

    kind: Literal["bags"]
    path: str
    fps: float = field(
        metadata={"range": (1e-3, 1e4)}
    )  # output rate: frames are taken on a fixed grid at this rate
    image_topic: str  # sensor_msgs Image or CompressedImage -> data/<image_key>
    state_topic: str | None = None  # -> data/state; None: no state array
    action_topic: str | None = None  # -> data/action; required to import (schema v1 needs it)
    image_key: str = "eye_in_hand_image"
    # Fields that make a vector: '+'-joined paths, e.g. "position", "position+velocity"
    # (JointState, ordered by joint name), "linear+angular" (Twist[Stamped]),
    # "position+orientation" (Pose[Stamped]), "data" (Float64MultiArray). None: by type.
    state_field: str | None = None
    action_field: str | None = None
    joint_names: list[str] | None = None  # JointState order; None: as in the first message
    size: str | None = None  # output image size "HxW"; None: as recorded
    clock: Literal["header", "log"] = "header"  # align on header stamps or on log time
    tolerance: float = field(
        default=0.5, metadata={"range": (0.0, 1e6)}
    )  # seconds a stream may be stale at a grid time
    on_gap: Literal["drop", "fail"] = "drop"
    on_bad_stamp: Literal["log", "fail"] = "log"  # invalid header stamps: use log time, or fail
    on_nonfinite: Literal["fail", "keep"] = (
        "fail"  # NaN / inf in a state or action: refuse, or keep
    )
    # A bag whose index declares more messages than can be read: refuse, or import what can be
    # read (the report counts what was lost).
    on_lost_messages: Literal["fail", "import"] = "fail"
    storage: StorageConfig = StorageConfig()  # how the camera frames are stored


SourceConfig = Hdf5SourceConfig | BagSourceConfig


FeatureMethod = Literal["models", "ground_truth"]


@dataclass(frozen=True)
class DepthConfig:
    """Depth-Anything-V2: relative disparity, resized to the frame, normalised into [0, 1].

    Normalisation is a robust min-max: the `low`/`high` quantiles of a frame (or of an episode)
    map to 0 and 1, values beyond them are clipped; `low: 0, high: 1` is plain min-max.
    `method: ground_truth` takes the disparity from the source's own depth maps instead (a
    simulator's `<camera>_depth`, see `pipeline.ground_truth`), normalised the same way.
    """

    method: FeatureMethod = "models"
    normalize: Literal["frame", "episode"] = "frame"
    low: float = field(default=0.02, metadata={"range": (0.0, 1.0)})
    high: float = field(default=0.98, metadata={"range": (0.0, 1.0)})
    batch_size: int = field(default=8, metadata={"range": (1, None)})
    device: str = "auto"  # auto: CUDA when present, else CPU; or cpu, cuda, cuda:1, ...


@dataclass(frozen=True)
class SegmentConfig:
    """Grounded-SAM2: Grounding DINO boxes from the prompt, one SAM2 mask per box, fused by max.

    Thresholds default to the Grounded-SAM-2 local demo's. `fuse_mode: binary` fuses masks
    thresholded at logit 0; `prob` fuses their sigmoid probabilities. The `max_detections`
    highest-scoring boxes per frame are kept (and stored, padded to that K).
    `detector_size` is Grounding DINO's shortest image edge (None: the processor's, 800).
    `method: ground_truth` takes the prompt classes' pixels from the source's own segmentation
    (a simulator's `<camera>_segmentation_<kind>`, see `pipeline.ground_truth`) instead of
    running the models; the thresholds and `fuse_mode` then do not apply.
    """

    method: FeatureMethod = "models"
    box_threshold: float = field(default=0.35, metadata={"range": (0.0, 1.0)})
    text_threshold: float = field(default=0.25, metadata={"range": (0.0, 1.0)})
    fuse: Literal["max"] = "max"
    fuse_mode: Literal["binary", "prob"] = "binary"
    per_class: bool = False
    max_detections: int = field(default=16, metadata={"range": (1, None)})
    detector_size: int | None = field(default=None, metadata={"range": (32, None)})
    batch_size: int = field(default=8, metadata={"range": (1, None)})
    device: str = "auto"  # auto: CUDA when present, else CPU; or cpu, cuda, cuda:1, ...


@dataclass(frozen=True)
class VariantConfig:
    """A source seen through a prompt: segment@ and assemble@ run once per variant."""

    source: str
    prompt: str  # Grounding DINO classes, e.g. "rice. bowl."; must name at least one class
    cameras: list[str] | None = None  # cameras to segment and assemble; None: every camera


@dataclass(frozen=True)
class RayConfig:
    """Where and how the models run (not what they compute, so no stage lists these keys).

    `address` null: a local Ray instance, unless RAY_ADDRESS names a running cluster. Each of
    `actors` actors holds one copy of the model and reserves `cpus_per_actor` CPUs and
    `num_gpus_per_actor` GPUs; Ray would then run torch on `cpus_per_actor` threads, so the
    thread count is set explicitly: `threads_per_actor` (null: the node's cores / actors).
    Episodes are cut into tasks of at most `frames_per_task` frames, which bounds memory.
    `enabled: false` runs the models in the stage's own process instead (no Ray start-up: small
    jobs, laptops, tests); the stores are the same bytes either way (same batches, same
    thread rule: `pipeline.execution.threads.model_threads`).
    """

    enabled: bool = True
    address: str | None = None
    num_gpus_per_actor: float = field(default=0, metadata={"range": (0.0, None)})
    actors: int = field(default=1, metadata={"range": (1, 1024)})
    cpus_per_actor: float = field(default=1.0, metadata={"range": (0.0, 1024.0)})
    threads_per_actor: int | None = field(default=None, metadata={"range": (1, 1024)})
    frames_per_task: int = field(default=64, metadata={"range": (1, 100000)})


Obs = Literal["mask", "depth", "rgb"]
OBS_MODES = (["mask", "depth"], ["mask"], ["depth"], ["rgb"])  # S², Semantic, Spatial, RGB
TRAIN: dict[str, Any] = {"stage": "train"}  # field metadata: the stage that reads the key
EVALUATE: dict[str, Any] = {"stage": "evaluate"}


@dataclass(frozen=True)
class ExperimentConfig:
    """A policy trained on a variant (train@<name>) and evaluated offline (evaluate@<name>).

    `obs` picks the image channels: `[mask, depth]` is S²-Diffusion, `[mask]` Semantic- and
    `[depth]` Spatial-Diffusion (channels of the variant's assembled dataset), `[rgb]` the RGB
    diffusion policy (the camera of the variant's imported store). The defaults are the paper's
    recipe with diffusion_policy's CNN sizes. Each key's `stage` metadata says which stage reads
    it; dvc.yaml lists exactly those keys, so changing `eval_on` never retrains.
    """

    variant: str = field(metadata=TRAIN)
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
    down_dims: list[int] = field(default_factory=lambda: [256, 512, 1024], metadata=TRAIN)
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
    resnet_widths: list[int] = field(default_factory=lambda: [64, 128, 256, 512], metadata=TRAIN)
    inference_steps: int = field(default=16, metadata={**EVALUATE, "range": (1, 100)})
    eval_windows: int | None = field(default=256, metadata={**EVALUATE, "range": (1, None)})
    device: str = "auto"  # where, not what: no stage lists it (auto: CUDA when present)


def experiment_keys(stage: str) -> list[str]:
    """The `experiments.<name>.*` keys `stage` ("train" or "evaluate") reads, as dvc.yaml lists
    them (DVC needs each listed key present in params.yaml)."""
    return [
        f.name for f in dataclasses.fields(ExperimentConfig) if f.metadata.get("stage") == stage
    ]


def check_experiment(exp: ExperimentConfig, where: str) -> ExperimentConfig:
    """What field ranges cannot say: a known channel set, shapes the U-Net can take."""
    if exp.obs not in OBS_MODES:
        modes = ", ".join(str(m).replace("'", "") for m in OBS_MODES)
        raise ConfigError(f"{where}.obs is {exp.obs}; it must be one of {modes}")
    if exp.n_obs_steps > exp.horizon or exp.n_obs_steps - 1 + exp.n_action_steps > exp.horizon:
        raise ConfigError(
            f"{where}: n_obs_steps - 1 + n_action_steps ({exp.n_obs_steps - 1} + "
            f"{exp.n_action_steps}) must not exceed horizon ({exp.horizon})"
        )
    if not exp.resnet_widths or any(w < 16 or w % 16 for w in exp.resnet_widths):
        raise ConfigError(
            f"{where}.resnet_widths is {exp.resnet_widths}; it needs at least one stage, each "
            "width a multiple of 16 (GroupNorm takes groups of 16 channels)"
        )
    if not exp.down_dims or any(d < 1 or d % exp.n_groups for d in exp.down_dims):
        raise ConfigError(
            f"{where}.down_dims is {exp.down_dims}; it needs at least one width, each a "
            f"multiple of n_groups ({exp.n_groups})"
        )
    if exp.horizon % 2 ** (len(exp.down_dims) - 1):
        raise ConfigError(
            f"{where}.horizon ({exp.horizon}) must be divisible by 2^(len(down_dims) - 1) = "
            f"{2 ** (len(exp.down_dims) - 1)}: the U-Net halves it at each level but the last"
        )
    if exp.image_size is not None and (
        len(exp.image_size) != 2 or min(exp.image_size) < 8 or max(exp.image_size) > 4096
    ):
        raise ConfigError(
            f"{where}.image_size is {exp.image_size}; it must be [height, width], each 8 to "
            "4096 pixels, or null for the stored size"
        )
    if exp.kernel_size % 2 == 0 or exp.step_embed_dim % 2:
        raise ConfigError(
            f"{where}: kernel_size ({exp.kernel_size}) must be odd and step_embed_dim "
            f"({exp.step_embed_dim}) even"
        )
    return exp


@dataclass(frozen=True)
class Params:
    sources: dict[str, SourceConfig] = field(default_factory=dict)
    models: ModelsConfig = ModelsConfig()
    depth: DepthConfig = DepthConfig()
    segment: SegmentConfig = SegmentConfig()
    variants: dict[str, VariantConfig] = field(default_factory=dict)
    ray: RayConfig = RayConfig()
    experiments: dict[str, ExperimentConfig] = field(default_factory=dict)


# -- what each stage reads: its section, built from Params, handed to its library function ---


@dataclass(frozen=True)
class DepthStage:
    """depth@<source>: `depth.*` and the depth model (dvc.yaml lists exactly those keys)."""

    depth: DepthConfig
    models: ModelsConfig
    ray: RayConfig


@dataclass(frozen=True)
class SegmentStage:
    """segment@<variant>: the variant's prompt and cameras, `segment.*`, detector, segmenter."""

    variant: str
    prompt: str
    cameras: list[str] | None
    segment: SegmentConfig
    models: ModelsConfig
    ray: RayConfig


@dataclass(frozen=True)
class AssembleStage:
    """assemble@<variant>: the variant (its name, prompt and cameras, for the record)."""

    variant: str
    prompt: str
    cameras: list[str] | None


def _variant(params: Params, name: str, origin: str) -> VariantConfig:
    if name not in params.variants:
        known = ", ".join(params.variants) or "none defined"
        raise ConfigError(f"{origin}: no variant {_short(name)} under variants (known: {known})")
    return params.variants[name]


def depth_stage(params: Params) -> DepthStage:
    return DepthStage(params.depth, params.models, params.ray)


def segment_stage(params: Params, variant: str, origin: str = "params.yaml") -> SegmentStage:
    v = _variant(params, variant, origin)
    return SegmentStage(variant, v.prompt, v.cameras, params.segment, params.models, params.ray)


def assemble_stage(params: Params, variant: str, origin: str = "params.yaml") -> AssembleStage:
    v = _variant(params, variant, origin)
    return AssembleStage(variant, v.prompt, v.cameras)


def experiment(params: Params, name: str, origin: str = "params.yaml") -> ExperimentConfig:
    """train@<name> and evaluate@<name>: the experiment's section (its variant must exist)."""
    if name not in params.experiments:
        known = ", ".join(params.experiments) or "none defined"
        raise ConfigError(f"{origin}: no experiment {name!r} under experiments (known: {known})")
    return params.experiments[name]


def source_stage(params: Params, source: str, origin: str = "params.yaml") -> SourceConfig:
    if source not in params.sources:
        known = ", ".join(params.sources) or "none defined"
        raise ConfigError(f"{origin}: no source {_short(source)} under sources (known: {known})")
    return params.sources[source]


_SINGULAR = {"sources": "source", "variants": "variant", "experiments": "experiment"}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Check `value` against the annotation `tp` and build dataclasses; raise naming `where`."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        kinds = [a for a in options if dataclasses.is_dataclass(a) and "kind" in _hints(a)]
        if kinds:
            return _convert_tagged(kinds, value, where)
        errors = []
        for option in options:
            try:
                return _convert(option, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0])
    if origin is Literal:
        if value not in args:
            allowed = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{where} is {_short(value)}; allowed: {allowed}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be a list, got {_short(value)}")
        return [_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a mapping, got {_short(value)}")
        return {
            check_name(k, _SINGULAR.get(where, where)): _convert(args[1], v, f"{where}.{k}")
            for k, v in value.items()
        }
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {_short(value)}")
        return float(value)
    if tp is int or tp is bool or tp is str:
        if type(value) is not tp:
            raise ConfigError(f"{where} must be {_type_name(tp)}, got {_short(value)}")
        return value
    raise TypeError(f"unsupported annotation {tp!r} at {where}")  # a bug here, not user input


def _hints(cls: Any) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _convert_tagged(options: list[Any], value: Any, where: str) -> Any:
    if not isinstance(value, dict) or "kind" not in value:
        raise ConfigError(f"{where} needs a 'kind' key")
    for option in options:
        if value["kind"] in typing.get_args(_hints(option)["kind"]):
            return _build(option, value, where)
    allowed = ", ".join(repr(typing.get_args(_hints(o)["kind"])[0]) for o in options)
    raise ConfigError(f"{where}.kind is {_short(value['kind'])}; allowed: {allowed}")


Label = Callable[[str], str]


def _build(cls: Any, value: Any, where: str, label: Label | None = None) -> Any:
    if value is None:
        value = {}
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a mapping, got {_short(value)}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(_cut(str(k)) for k in set(value) - set(fields))
    if unknown:
        known = ", ".join(fields)
        raise ConfigError(
            f"unknown key {where + '.' if where else ''}{unknown[0]} (known keys: {known})"
        )
    kwargs = {}
    for name, f in fields.items():
        path = f"{where}.{name}" if where else label(name) if label else name
        if name in value:
            kwargs[name] = _convert(hints[name], value[name], path)
            _check_range(f, kwargs[name], path)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"missing required key {path}")
    return cls(**kwargs)


def _check_range(f: dataclasses.Field[Any], value: Any, path: str) -> None:
    """Bounds declared as field metadata `range: (low, high)`, either end None for open."""
    low, high = f.metadata.get("range", (None, None))
    if value is None:
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{path} is {value!r}; it must be a finite number")
    if (low is not None and value < low) or (high is not None and value > high):
        span = f"at least {low}" if high is None else f"between {low} and {high}"
        raise ConfigError(f"{path} is {_short(value)}; it must be {span}")


def flag(name: str) -> str:
    """How a config key is spelt on the command line: `box_threshold` -> `--box-threshold`."""
    return "--" + name.replace("_", "-")


def parse_section(cls: type[T], data: Any, origin: str, *, label: Label | None = None) -> T:
    """Validate one section (a source, `segment`, ...) given as a mapping, e.g. built from
    command-line options, with the same checks, ranges and defaults as params.yaml's.
    `label` names a key in messages (`flag`: as the command-line option that set it)."""
    try:
        section: T = _build(cls, data, "", label)
    except ConfigError as exc:
        raise ConfigError(f"{origin}: {exc}") from None
    return section


def parse_params(data: Any, origin: str = "params.yaml") -> Params:
    """Validate a parsed params mapping and check the cross-references between sections."""
    try:
        params: Params = _build(Params, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{origin}: {exc}") from None
    if params.depth.low >= params.depth.high:
        raise ConfigError(
            f"{origin}: depth.low ({params.depth.low}) must be below "
            f"depth.high ({params.depth.high})"
        )
    for name, variant in params.variants.items():
        if variant.source not in params.sources:
            raise ConfigError(
                f"{origin}: variants.{name}.source is {_short(variant.source)}, which is not in "
                f"sources ({', '.join(params.sources) or 'none defined'})"
            )
        check_prompt(variant.prompt, f"{origin}: variants.{name}.prompt")
    for name, exp in params.experiments.items():
        check_experiment(exp, f"{origin}: experiments.{name}")
        for ref, key in [(exp.variant, "variant"), *((v, "eval_on") for v in exp.eval_on)]:
            if ref not in params.variants:
                raise ConfigError(
                    f"{origin}: experiments.{name}.{key} names {_short(ref)}, which is not in "
                    "variants"
                )
    return params


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read and validate params.yaml."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder; give the params file, e.g. {path / 'params.yaml'}")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: not found; run from the repository root") from None
    except OSError as exc:
        raise ConfigError(f"cannot read the params file: {os_error_message(exc, path)}") from None
    return parse_params(load_yaml(path, data), str(path))


def to_dict(obj: Any) -> Any:
    """A section as plain JSON-able data, for recording in a store's attributes."""
    return dataclasses.asdict(obj)
