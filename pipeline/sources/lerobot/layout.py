"""The LeRobot v3.0 dataset layout, as lerobot's own code writes and reads it
(`lerobot/datasets/utils.py`, `lerobot_dataset.py`, `video_utils.py`): the one place both the
importer here and the exporter (`pipeline.exports.lerobot`) take paths and names from.

A dataset is a folder: `meta/info.json` (version, fps, features, totals, path templates),
`meta/stats.json`, `meta/tasks.parquet` (task text as the index, `task_index`),
`meta/episodes/chunk-CCC/file-FFF.parquet` (one row per episode: its length, tasks, where its
frames and video spans are), `data/chunk-CCC/file-FFF.parquet` (one row per frame, every
feature that is not a video) and `videos/<key>/chunk-CCC/file-FFF.mp4` (episodes back to back,
each at `from_timestamp` within its file).
"""

from __future__ import annotations

from typing import Any

from pipeline import schema

CODEBASE_VERSION = "v3.0"
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
CHUNK_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100  # a data file is closed past this size
VIDEO_FILE_MB = 200  # and a video file past this one
# What s2-pipeline writes beside lerobot's files: what it exported from (provenance).
EXPORT_RECORD = "meta/s2_export.json"

# The per-frame columns every v3 dataset has, whatever its features.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
STATE = "observation.state"
ACTION = "action"
IMAGES_PREFIX = "observation.images."
IMAGE_NAMES = ["height", "width", "channels"]


def chunk_file(n: int) -> tuple[int, int]:
    """The (chunk, file) indices of the n-th file of a kind, CHUNK_SIZE files a chunk."""
    return n // CHUNK_SIZE, n % CHUNK_SIZE


def rgb_key(camera: str) -> str:
    """A camera's video feature: `observation.images.<base>` (`robot0_eye_in_hand_image` ->
    `observation.images.robot0_eye_in_hand`); a camera a LeRobot import named by its key
    (`observation.images.front`, `observation.image`) keeps it."""
    if camera.startswith("observation."):
        return camera
    return f"{IMAGES_PREFIX}{schema.camera_base(camera)}"


def mask_key(camera: str) -> str:
    return f"{rgb_key(camera)}_mask"


def depth_key(camera: str) -> str:
    return f"{rgb_key(camera)}_depth"
