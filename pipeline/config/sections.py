"""params.yaml's sections, one frozen dataclass each: what a key may hold and its default.

The annotations are the schema: `pipeline.config.parse` checks a mapping against them (types,
`Literal` choices, `range` metadata) and builds these classes, so a section is typed and
validated by the time any stage reads it. Nothing here reads a file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pipeline.config.experiments import ExperimentConfig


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


ImageCodec = Literal["auto", "lz4", "zstd", "jpegxl", "delta-zstd", "h264-lossless", "h264"]


@dataclass(frozen=True)
class StorageConfig:
    """How an import stores its camera frames (docs/storage.md; figures in benchmarks/README.md).

    `images`: `auto` (the default) measures the lossless candidates on the source's first frames
    and keeps the smallest (pipeline.store.codecs `choose`); `jpegxl` lossless JPEG-XL, one
    frame a chunk (smallest on single photos); `delta-zstd` each frame minus the previous one,
    zstd over 32-frame chunks (smallest on most recordings); `zstd` Blosc zstd with bit
    shuffling (lossless, opens with zarr alone); `lz4` Blosc lz4 (lossless, fastest, barely
    compresses noisy frames); `h264-lossless` libx264 at qp 0 (lossless, smallest on some
    cameras, ~10x slower window reads); `h264` H.264 in RGB at `crf`, lossy, for camera frames
    only: masks, depth, low-dim and actions are always stored losslessly.
    `chunk_frames`: frames per chunk (null: the codec's rule; h264 codes each chunk as one
    group of pictures).
    """

    images: ImageCodec = "auto"
    crf: int = field(default=14, metadata={"range": (0, 51)})  # h264: 0 lossless .. 51 worst
    chunk_frames: int | None = field(default=None, metadata={"range": (1, 1024)})


@dataclass(frozen=True)
class Hdf5SourceConfig:
    """A robomimic / RoboCasa HDF5 file."""

    kind: Literal["hdf5"]
    path: str
    cameras: list[str] | None = None  # None: every uint8 (T,H,W,3) obs key
    # None: every other obs key (groups under obs/ left out); `a/b/c`: a dataset inside groups
    lowdim: list[str] | None = None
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
    joint_names: list[str] | None = field(
        default=None, metadata={"names": True}
    )  # JointState order (and the names of unnamed joints); None: as in the first message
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


@dataclass(frozen=True)
class LerobotSourceConfig:
    """A local LeRobot v3.0 dataset folder (meta/info.json, data/, videos/)."""

    kind: Literal["lerobot"]
    path: str
    cameras: list[str] | None = None  # feature keys; None: every RGB video or image feature
    on_nonfinite: Literal["fail", "keep"] = "fail"  # NaN / inf in a state or action
    storage: StorageConfig = StorageConfig()  # how the camera frames are stored


SourceConfig = Hdf5SourceConfig | BagSourceConfig | LerobotSourceConfig


FeatureMethod = Literal["models", "ground_truth"]


@dataclass(frozen=True)
class DepthConfig:
    """Depth-Anything-V2: relative disparity, resized to the frame, normalised into [0, 1].

    Normalisation is a robust min-max: the `low`/`high` quantiles of a frame (or of an episode)
    map to 0 and 1, values beyond them are clipped; `low: 0, high: 1` is plain min-max.
    `method: ground_truth` takes the disparity from the source's own depth maps instead (a
    simulator's `<camera>_depth`, see `pipeline.features.ground_truth`), normalised the same way.
    """

    method: FeatureMethod = "models"
    normalize: Literal["frame", "episode"] = "frame"
    low: float = field(default=0.02, metadata={"range": (0.0, 1.0)})
    high: float = field(default=0.98, metadata={"range": (0.0, 1.0)})
    batch_size: int = field(default=8, metadata={"range": (1, 1024)})  # frames a model call
    device: str = "auto"  # auto: CUDA when present, else CPU; or cpu, cuda, cuda:1, ...


@dataclass(frozen=True)
class SegmentConfig:
    """Grounded-SAM2: Grounding DINO boxes from the prompt, one SAM2 mask per box, fused by max.

    Thresholds default to the Grounded-SAM-2 local demo's. `fuse_mode: binary` fuses masks
    thresholded at logit 0; `prob` fuses their sigmoid probabilities. The `max_detections`
    highest-scoring boxes per frame are kept (and stored, padded to that K).
    `detector_size` is Grounding DINO's shortest image edge (None: its saved processor's: 800 for
    the real model, 64 for the smoke models).
    `method: ground_truth` takes the prompt classes' pixels from the source's own segmentation
    (a simulator's `<camera>_segmentation_<kind>`, see `pipeline.features.ground_truth`) instead of
    running the models; the thresholds and `fuse_mode` then do not apply.
    `mode: frame` detects and segments every frame; `mode: track` detects on each episode's
    first frame and every `redetect_every` frames (and on the frame after the tracked masks
    fell below `pipeline.features.tracking.REDETECT_AREA_FRACTION` of their area at the last
    detection) and propagates the masks in between with SAM2's video model
    (`pipeline.features.tracking`); same store layout, work items of whole episodes.
    """

    method: FeatureMethod = "models"
    box_threshold: float = field(default=0.35, metadata={"range": (0.0, 1.0)})
    text_threshold: float = field(default=0.25, metadata={"range": (0.0, 1.0)})
    fuse: Literal["max"] = "max"
    fuse_mode: Literal["binary", "prob"] = "binary"
    per_class: bool = False
    # Bounded: each sizes what the models allocate (Grounding DINO has 900 queries; the real
    # model's input edge is 800), so a typo cannot ask the allocator for terabytes.
    max_detections: int = field(default=16, metadata={"range": (1, 1000)})
    detector_size: int | None = field(default=None, metadata={"range": (32, 4096)})
    batch_size: int = field(default=8, metadata={"range": (1, 1024)})
    device: str = "auto"  # auto: CUDA when present, else CPU; or cpu, cuda, cuda:1, ...
    # frame, by measurement: benchmarks/tracking.py, track 1.41x frame's frames/s on a CPU
    mode: Literal["frame", "track"] = "frame"
    redetect_every: int = field(default=10, metadata={"range": (1, 100000)})  # frames, track


@dataclass(frozen=True)
class VariantConfig:
    """A source seen through a prompt: segment@ and assemble@ run once per variant."""

    source: str
    prompt: str  # Grounding DINO classes, e.g. "rice. bowl."; must name at least one class
    cameras: list[str] | None = None  # cameras to segment and assemble; None: every camera


@dataclass(frozen=True)
class RayConfig:
    """Where and how the models run (not what they compute, so no stage lists these keys).

    `address` null: a local Ray instance, unless RAY_ADDRESS names a running cluster. Each actor
    holds one copy of the model, reserves `cpus_per_actor` CPUs, `num_gpus_per_actor` GPUs and
    `memory_gib_per_actor` GiB of Ray's memory resource (0: none), all on one node, and runs
    torch on `threads_per_actor` threads (default 1: the frames are shared among actors, not
    each op among threads, which keeps a store's bytes independent of the actor count and
    degrades gently on a busy machine; docs/DESIGN.md, "Threads"). `actors` null: as many as
    the cluster's nodes hold, at most one per work item. A request no node can hold is refused
    before submitting; the actors must start (an autoscaler's new node included, their model
    loaded) within `start_timeout_s` seconds (`pipeline.execution.resources`).
    Episodes are cut into tasks of at most `frames_per_task` frames, which bounds memory.
    `frames_from`: where an actor's frames come from: `store`, it reads them from the input
    store's path; `driver`, the driver reads them and ships them through Ray's object store
    (nodes without the driver's disk), at most two items per actor in flight; `auto`, `store`
    when every node that can hold an actor reads the same store at that path (a probe per
    node), else `driver` (docs/ray.md, "A cluster without a shared disk").
    `enabled: false` runs the models in the stage's own process instead (no Ray start-up: small
    jobs, laptops, tests); the stores are the same bytes either way (same batches, same
    thread rule: `pipeline.execution.threads.model_threads`).
    """

    enabled: bool = True
    address: str | None = None
    num_gpus_per_actor: float = field(default=0, metadata={"range": (0.0, 1024.0)})
    actors: int | None = field(default=None, metadata={"range": (1, 1024)})
    cpus_per_actor: float = field(default=1.0, metadata={"range": (0.0, 1024.0)})
    memory_gib_per_actor: float = field(default=0.0, metadata={"range": (0.0, 65536.0)})
    threads_per_actor: int | None = field(default=1, metadata={"range": (1, 1024)})
    frames_per_task: int = field(default=64, metadata={"range": (1, 100000)})
    frames_from: Literal["auto", "store", "driver"] = "auto"
    start_timeout_s: float = field(default=600.0, metadata={"range": (1.0, 86400.0)})


@dataclass(frozen=True)
class TinyModelsConfig:
    """`s2 models tiny`'s options (not a params.yaml section). The tiny models' sizes are fixed
    in `pipeline.features.models.tiny`; only the seed of their random weights is chosen."""

    seed: int = field(default=0, metadata={"range": (0, 2**31 - 1)})


@dataclass(frozen=True)
class SampleHdf5Config:
    """`s2 sample hdf5`'s options (not a params.yaml section), bounded like one: a typo must
    not ask for a file of terabytes or a run of days. `size`: the cameras' side in pixels."""

    demos: int = field(default=6, metadata={"range": (1, 1000)})
    seed: int = field(default=0, metadata={"range": (0, 2**31 - 1)})
    frames: int | None = field(default=None, metadata={"range": (1, 10000)})  # None: expert's
    size: int = field(default=128, metadata={"range": (16, 1024)})


@dataclass(frozen=True)
class SampleBagsConfig:
    """`s2 sample bags`'s options (not a params.yaml section), bounded as `SampleHdf5Config`."""

    episodes: int = field(default=6, metadata={"range": (1, 1000)})
    seed: int = field(default=0, metadata={"range": (0, 2**31 - 1)})


@dataclass(frozen=True)
class CacheConfig:
    """The per-episode feature cache of the model stages (docs/DESIGN.md, "Feature cache").

    Each episode's depth or masks are kept under a key of what determines them (its frames,
    the stage's params, the weights, the thread count, the code), so a killed stage resumes
    and a grown source computes only its new episodes; the stores DVC tracks are the same
    bytes either way, so no stage lists these keys. `dir` null: $S2_CACHE_DIR/features, else
    $XDG_CACHE_HOME (~/.cache)/s2-pipeline/features; a relative path is taken from the current
    folder, as every path of params.yaml is (`data/cache` is git- and DVC-ignored).
    """

    enabled: bool = True
    dir: str | None = None


ExportFormat = Literal["diffusion-policy", "robomimic", "lerobot"]  # `s2 export --to`


@dataclass(frozen=True)
class ExportConfig:
    """export@<name>: a variant's dataset in another trainer's layout (docs/formats.md), written
    to data/exports/<name>. `rgb`: carry the camera frames of the variant's imported store.
    `fps` (lerobot only, as `s2 export --fps`): the frame rate where the source records none."""

    variant: str
    to: ExportFormat
    rgb: bool = True
    fps: float | None = None


@dataclass(frozen=True)
class Params:
    """The whole file: every section, each with its defaults when left out."""

    sources: dict[str, SourceConfig] = field(default_factory=dict)
    models: ModelsConfig = ModelsConfig()
    depth: DepthConfig = DepthConfig()
    segment: SegmentConfig = SegmentConfig()
    variants: dict[str, VariantConfig] = field(default_factory=dict)
    ray: RayConfig = RayConfig()
    cache: CacheConfig = CacheConfig()
    experiments: dict[str, ExperimentConfig] = field(default_factory=dict)
    exports: dict[str, ExportConfig] = field(default_factory=dict)
