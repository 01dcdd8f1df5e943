"""Zarr schema, version 1: the only definer of the store layout.

The layout follows diffusion_policy's ReplayBuffer so existing tools read it: per-frame arrays
concatenated over time under `data/`, cumulative exclusive episode ends in `meta/episode_ends`.
Every store's root attributes carry `schema` (its kind), `schema_version` and provenance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
KINDS = ("imported", "depth", "mask", "dataset")

DATA = "data"
ACTION = "data/action"
EPISODE_ENDS = "meta/episode_ends"  # int64, cumulative, exclusive
EPISODE_NAME = "meta/episode_name"  # str: source demo or bag name
EPISODE_INSTRUCTION = "meta/episode_instruction"  # str: language instruction, "" where none
FILTER_PREFIX = "meta/filter/"  # meta/filter/<key>: int64 episode indices of a subset
# meta/frames_sha256/<camera>: str (E,), imported stores: the sha256 of each episode's uint8
# frames of that camera as a reader decodes them (losslessly stored cameras only), so a
# per-episode result can be keyed by the frames it was computed from (pipeline.store.cache).
FRAMES_DIGEST_PREFIX = "meta/frames_sha256/"

STATS_PREFIX = "meta/stats/"  # meta/stats/<array>/<stat>: per-episode statistics (dataset)
STATS = ("count", "sum", "sumsq", "min", "max")  # (E,) count, (E, D) the others; float64

# Root attribute names.
ATTR_SCHEMA = "schema"
ATTR_VERSION = "schema_version"
ATTR_PRODUCER = "producer"  # {"name", "version"}
ATTR_PARAMS = "params"  # the exact params the producing step used
ATTR_SOURCE = "source"  # the recording: {"kind", "path", "sha256", ...}, carried into every store
ATTR_INPUTS = "inputs"  # derived stores: role -> what the input store was (see `input_record`)
ATTR_MODELS = "models"  # derived stores: role -> {"id", "revision", "weights_sha256", "smoke"}
ATTR_CAMERAS = "cameras"  # the camera keys (imported) or the cameras a derived store covers
ATTR_SMOKE = "smoke_models"  # True when any model behind the store was a tiny random one
ATTR_GENERATION = "generation"  # a token of what the store holds (StoreWriter._generation)
ATTR_FILES = "files"  # relative path -> [bytes, crc32c]: every file the commit wrote
# array -> {"codec", "lossy", "chunk_rows"[, "auto": what `images: auto` measured]}
ATTR_STORAGE = "storage"  # how the writer stored each array
ATTR_LOWDIM = "lowdim"  # imported and dataset stores: the low-dim arrays under data/
ATTR_MAPS = "maps"  # imported stores: the per-frame maps under data/ (a simulator's depth, ...)

# Per-camera arrays of derived stores are named after the camera, as robomimic names depth
# observations (`robot0_eye_in_hand_image` -> `robot0_eye_in_hand_depth`).
CAMERA_SUFFIXES = ("_image", "_rgb")
DEPTH_DTYPE = np.dtype(np.float16)  # z_d in [0, 1]: 11 significant bits, half of float32
MASK_DTYPE = np.dtype(np.uint8)  # z_f in [0, 1], scaled to 0..255
MASK_SCALE = 255
# An array whose name contains one of these is never a camera's frames, whatever its shape.
NOT_CAMERA_WORDS = ("depth", "mask", "segmentation", "spatial_semantic", "action")
# Ground truth a simulator records beside a camera, named as robosuite names it: the imported
# `<camera>_depth` (T, H, W) or (T, H, W, 1), distance from the camera (any unit), and
# `<camera>_segmentation_<kind>` (T, H, W[, 1]) integer ids, whose names the source's
# `env_args` lists under SEGMENTATION_CLASSES (kind -> {id: name}), at its top level or in
# `env_kwargs`. The ground-truth feature provider (`segment.method`/`depth.method`:
# ground_truth) builds mask and depth stores from them.
SEGMENTATION_KINDS = ("class", "instance", "element")  # looked for in this order
SEGMENTATION_CLASSES = "segmentation_classes"
ATTR_GROUND_TRUTH = "ground_truth"  # True on stores built from ground truth, never from models
SPATIAL_SEMANTIC_DTYPE = np.dtype(np.float16)  # dataset: (T, C, H, W), channels in [0, 1]
CHANNELS = ("mask", "depth")  # the spatial-semantic channels, in this order

# Shards hold whole chunks and are written whole, once; this bounds a writer's memory and keeps
# a store to a handful of files (DVC's cost grows with file count).
SHARD_BYTES = 32 * 2**20
MAX_SHARD_ROWS = 65536
VECTOR_CHUNK_ROWS = (
    1024  # low-dim rows per chunk: one frame a chunk would cost more index than data
)
# Image and map chunks: zarr-python costs ~0.5 ms per chunk read, so small frames are grouped up to
# the trainer's 16-frame window; a frame of more than CHUNK_BYTES is a chunk of its own, because
# decoding it costs more than zarr's per-chunk overhead (benchmarks/storage.py measures both).
WINDOW_FRAMES = 16
CHUNK_BYTES = 2**20


@dataclass(frozen=True)
class Layout:
    """How one per-frame array is cut: rows per chunk and rows per shard."""

    chunk_rows: int
    shard_rows: int


def layout_for(
    row_shape: tuple[int, ...], dtype: np.dtype, chunk_rows: int | None = None
) -> Layout:
    """Images and maps (a row of 2+ dims) get chunks of up to WINDOW_FRAMES frames and about
    CHUNK_BYTES (at least one frame); vectors get row blocks. `chunk_rows` overrides the rule."""
    row_bytes = max(1, math.prod(row_shape) * np.dtype(dtype).itemsize)
    if chunk_rows is None:
        if len(row_shape) >= 2:
            chunk_rows = max(1, min(WINDOW_FRAMES, CHUNK_BYTES // row_bytes))
        else:
            chunk_rows = VECTOR_CHUNK_ROWS
    chunks_per_shard = max(1, SHARD_BYTES // (row_bytes * chunk_rows))
    shard_rows = min(chunks_per_shard * chunk_rows, max(MAX_SHARD_ROWS, chunk_rows))
    return Layout(chunk_rows=chunk_rows, shard_rows=shard_rows)


def is_camera_array(kind: str, name: str, row_shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """A camera's frames: uint8 (H, W, 3) rows of an imported store, and nothing else (a depth or
    mask map, an action, anything of a derived store). Only these may ever be stored lossily."""
    base = name.rsplit("/", 1)[-1]
    return (
        kind == "imported"
        and np.dtype(dtype) == np.uint8
        and len(row_shape) == 3
        and row_shape[-1] == 3
        and not any(word in base for word in NOT_CAMERA_WORDS)
    )


def camera_base(camera: str) -> str:
    """`robot0_eye_in_hand_image` -> `robot0_eye_in_hand` (LIBERO's `eye_in_hand_rgb` too)."""
    for suffix in CAMERA_SUFFIXES:
        if camera.endswith(suffix) and len(camera) > len(suffix):
            return camera[: -len(suffix)]
    return camera


def depth_key(camera: str) -> str:
    """A depth store's array of `camera`; in an imported store, the same name is the
    simulator's ground-truth depth (robomimic names depth observations so)."""
    return f"{camera_base(camera)}_depth"


def segmentation_key(camera: str, kind: str) -> str:
    """An imported store's ground-truth segmentation of `camera` (robosuite's name)."""
    return f"{camera_base(camera)}_segmentation_{kind}"


def mask_key(camera: str) -> str:
    return f"{camera_base(camera)}_mask"


def detection_keys(camera: str) -> dict[str, str]:
    """The detections behind a camera's mask: boxes (T,K,4) xyxy frame pixels, scores (T,K),
    labels (T,K) int16 prompt-class index (-1 none or padding), count (T,) int32."""
    m = mask_key(camera)
    return {k: f"{m}_{k}" for k in ("boxes", "scores", "labels", "count")}


def per_class_key(camera: str) -> str:
    """(T, C, H, W) uint8: one mask per prompt class (`segment.per_class`)."""
    return f"{mask_key(camera)}_per_class"


def spatial_semantic_key(camera: str) -> str:
    return f"{camera_base(camera)}_spatial_semantic"


def stats_key(array: str, stat: str) -> str:
    return f"{STATS_PREFIX}{array}/{stat}"


def required_arrays(kind: str, attrs: dict[str, Any]) -> list[str]:
    """Arrays a store of `kind` must have beside meta/episode_ends; per camera for features."""
    cameras = attrs.get(ATTR_CAMERAS) or []
    if not isinstance(cameras, list):
        cameras = []
    per_camera = {"depth": depth_key, "mask": mask_key, "dataset": spatial_semantic_key}
    names = [ACTION] if kind in ("imported", "dataset") else []
    if kind in per_camera:
        names += [f"{DATA}/{per_camera[kind](str(c))}" for c in cameras]
    return names


def check_kind(kind: object, version: object) -> str | None:
    """Return why a store of this kind and version cannot be read, or None when it can."""
    if kind not in KINDS:
        return f"kind {kind!r} (expected one of {', '.join(KINDS)})"
    if type(version) is not int or version != SCHEMA_VERSION:  # JSON `true` is no version 1
        return f"schema_version {version!r} (this s2-pipeline reads version {SCHEMA_VERSION})"
    return None


def provenance(
    *,
    params: Any,
    source: dict[str, Any],
    inputs: dict[str, Any] | None = None,
    models: dict[str, Any] | None = None,
    cameras: list[str] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The root attributes every stage records, in one shape: the exact params it used, the
    recording it descends from (`source`, copied unchanged from store to store, so a dataset
    names the file and sha256 it was built from), the input stores, and the models."""
    attrs: dict[str, Any] = {ATTR_PARAMS: params, ATTR_SOURCE: source}
    if inputs is not None:
        attrs[ATTR_INPUTS] = inputs
    if models is not None:
        attrs[ATTR_MODELS] = models
        attrs[ATTR_SMOKE] = any(bool(m.get("smoke")) for m in models.values())
    if cameras is not None:
        attrs[ATTR_CAMERAS] = cameras
    attrs.update(extra)
    return attrs


# ---------------------------------------------------------------------------------------------
# The types of the root attributes


@dataclass(frozen=True)
class AttrType:
    """What a root attribute (or a field of one) must be: words for messages, and the test."""

    what: str
    ok: Callable[[Any], bool]
    fields: tuple[tuple[str, AttrType], ...] = ()  # a mapping's known fields, when present
    each: AttrType | None = None  # a mapping's every value (role -> record, array -> codec)


def _names(v: Any) -> bool:
    return isinstance(v, list) and all(isinstance(x, str) for x in v)


TEXT = AttrType("text", lambda v: isinstance(v, str))
INTEGER = AttrType("an integer", lambda v: type(v) is int)  # neither a bool nor "16"
BOOLEAN = AttrType("true or false", lambda v: isinstance(v, bool))
NAMES = AttrType("a list of names", _names)


def mapping(*fields: tuple[str, AttrType], each: AttrType | None = None) -> AttrType:
    return AttrType("a mapping", lambda v: isinstance(v, dict), tuple(fields), each)


def optional(t: AttrType) -> AttrType:
    return AttrType(f"{t.what} or null", lambda v: v is None or t.ok(v), t.fields, t.each)


MAPPING = mapping()
# What a derived store records of each input (`Store.record`).
_INPUT = mapping(
    ("path", TEXT),
    ("kind", TEXT),
    ("content", optional(TEXT)),
    ("source_sha256", optional(TEXT)),
)
_CODEC = mapping(("codec", TEXT), ("lossy", BOOLEAN), ("chunk_rows", INTEGER))
# Every root attribute a reader uses, with its type: checked at open (`check_attributes`), so a
# damaged or hand-edited attribute is refused by name, never misread (`schema_version: true`
# as version 1, `chunk_rows: "16"`). Attributes not listed here are the producer's business.
ATTR_TYPES: dict[str, AttrType] = {
    ATTR_SCHEMA: TEXT,
    ATTR_VERSION: INTEGER,
    ATTR_PRODUCER: mapping(("name", TEXT), ("version", TEXT)),
    ATTR_PARAMS: MAPPING,
    ATTR_SOURCE: mapping(("sha256", optional(TEXT)), ("path", TEXT)),
    ATTR_INPUTS: mapping(each=_INPUT),
    ATTR_MODELS: mapping(each=mapping(("smoke", BOOLEAN))),
    ATTR_STORAGE: mapping(each=_CODEC),
    ATTR_CAMERAS: NAMES,
    ATTR_LOWDIM: NAMES,
    ATTR_MAPS: NAMES,
    ATTR_SMOKE: BOOLEAN,
    ATTR_GROUND_TRUTH: BOOLEAN,
    ATTR_GENERATION: TEXT,
    "channels": NAMES,
    "variant": TEXT,
    "prompt": optional(TEXT),
    "classes": optional(NAMES),
    "method": TEXT,
    "segment": optional(MAPPING),
    "depth": optional(MAPPING),
    "import_report": MAPPING,
    "frames_without_detection": mapping(each=INTEGER),
}


def _short(value: Any) -> str:
    import json

    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_value(where: str, value: Any, t: AttrType) -> str | None:
    if not t.ok(value):
        return f"{where} is {_short(value)}, not {t.what}"
    if not isinstance(value, dict):
        return None
    for name, field_type in t.fields:
        if name in value and (why := _check_value(f"{where}.{name}", value[name], field_type)):
            return why
    if t.each is not None:
        for key, item in value.items():
            if why := _check_value(f"{where}[{_short(key)}]", item, t.each):
                return why
    return None


def check_attributes(attrs: dict[str, Any]) -> str | None:
    """Why the root attributes cannot be read (the first attribute of the wrong type, by name),
    or None. Absent attributes are not checked here: what a kind requires, its reader asks."""
    for name, t in ATTR_TYPES.items():
        if name in attrs and (why := _check_value(f"attribute {name!r}", attrs[name], t)):
            return why
    return None
