"""params.yaml: the only reader of it.

Each section is one frozen dataclass. `load_params` validates the whole file up front, so a
misspelt key, a wrong type or a missing required key fails before any stage does work, with the
key's dotted path in the message. DVC tracks the same keys granularly (see dvc.yaml), so a stage
reads only its own section.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar, Union

import yaml

from pipeline.errors import ConfigError

T = TypeVar("T")
NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]*")


def check_name(name: str, what: str) -> str:
    """Names become paths (data/imported/<name>.zarr): keep them to a safe alphabet."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ConfigError(
            f"{what} name {name!r} is not allowed: use lower-case letters, digits, '_' and '-', "
            "starting with a letter or digit"
        )
    return name


def check_prompt(prompt: Any, where: str) -> str:
    """A prompt names classes separated by '.': `"rice. bowl."`; at least one class."""
    if not isinstance(prompt, str) or not [p for p in prompt.split(".") if p.strip()]:
        raise ConfigError(f"{where} is {prompt!r}; it must name a class, e.g. 'rice. bowl.'")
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
    """How an import stores its camera frames (README, "Storage and codecs", has the figures).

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
        default=0.5, metadata={"range": (0.0, None)}
    )  # seconds a stream may be stale at a grid time
    on_gap: Literal["drop", "fail"] = "drop"
    on_bad_stamp: Literal["log", "fail"] = "log"  # invalid header stamps: use log time, or fail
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
    jobs, laptops, tests); the stores are the same bytes either way.
    """

    enabled: bool = True
    address: str | None = None
    num_gpus_per_actor: float = field(default=0, metadata={"range": (0.0, None)})
    actors: int = field(default=1, metadata={"range": (1, 1024)})
    cpus_per_actor: float = field(default=1.0, metadata={"range": (0.0, 1024.0)})
    threads_per_actor: int | None = field(default=None, metadata={"range": (1, 1024)})
    frames_per_task: int = field(default=64, metadata={"range": (1, 100000)})


@dataclass(frozen=True)
class ExperimentConfig:
    variant: str
    obs: list[str] = field(default_factory=lambda: ["mask", "depth"])
    eval_on: list[str] = field(default_factory=list)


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
        raise ConfigError(f"{origin}: no variant {name!r} under variants (known: {known})")
    return params.variants[name]


def depth_stage(params: Params) -> DepthStage:
    return DepthStage(params.depth, params.models, params.ray)


def segment_stage(params: Params, variant: str, origin: str = "params.yaml") -> SegmentStage:
    v = _variant(params, variant, origin)
    return SegmentStage(variant, v.prompt, v.cameras, params.segment, params.models, params.ray)


def assemble_stage(params: Params, variant: str, origin: str = "params.yaml") -> AssembleStage:
    v = _variant(params, variant, origin)
    return AssembleStage(variant, v.prompt, v.cameras)


def source_stage(params: Params, source: str, origin: str = "params.yaml") -> SourceConfig:
    if source not in params.sources:
        known = ", ".join(params.sources) or "none defined"
        raise ConfigError(f"{origin}: no source {source!r} under sources (known: {known})")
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
            raise ConfigError(f"{where} is {value!r}; allowed: {allowed}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return [_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a mapping, got {value!r}")
        return {
            check_name(k, _SINGULAR.get(where, where)): _convert(args[1], v, f"{where}.{k}")
            for k, v in value.items()
        }
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is int or tp is bool or tp is str:
        if type(value) is not tp:
            raise ConfigError(f"{where} must be {_type_name(tp)}, got {value!r}")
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
    raise ConfigError(f"{where}.kind is {value['kind']!r}; allowed: {allowed}")


def _build(cls: Any, value: Any, where: str) -> Any:
    if value is None:
        value = {}
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a mapping, got {value!r}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in set(value) - set(fields))
    if unknown:
        known = ", ".join(fields)
        raise ConfigError(
            f"unknown key {where + '.' if where else ''}{unknown[0]} (known keys: {known})"
        )
    kwargs = {}
    for name, f in fields.items():
        path = f"{where}.{name}" if where else name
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
    if (low is not None and value < low) or (high is not None and value > high):
        span = f"at least {low}" if high is None else f"between {low} and {high}"
        raise ConfigError(f"{path} is {value!r}; it must be {span}")


def parse_section(cls: type[T], data: Any, origin: str) -> T:
    """Validate one section (a source, `segment`, ...) given as a mapping, e.g. built from
    command-line options, with the same checks, ranges and defaults as params.yaml's."""
    try:
        section: T = _build(cls, data, "")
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
                f"{origin}: variants.{name}.source is {variant.source!r}, which is not in sources "
                f"({', '.join(params.sources) or 'none defined'})"
            )
        check_prompt(variant.prompt, f"{origin}: variants.{name}.prompt")
    for name, exp in params.experiments.items():
        for ref, key in [(exp.variant, "variant"), *((v, "eval_on") for v in exp.eval_on)]:
            if ref not in params.variants:
                raise ConfigError(
                    f"{origin}: experiments.{name}.{key} names {ref!r}, which is not in variants"
                )
    return params


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read and validate params.yaml."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: not found; run from the repository root") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}".replace("\n", " ")) from None
    return parse_params(data, str(path))


def to_dict(obj: Any) -> Any:
    """A section as plain JSON-able data, for recording in a store's attributes."""
    return dataclasses.asdict(obj)
