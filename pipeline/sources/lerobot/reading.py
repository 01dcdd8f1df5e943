"""Reading a LeRobot v3.0 folder: info.json, the episode and data parquet files, the videos.

Nothing read is trusted: every JSON value has its type checked, every path a template makes
stays inside the folder, every column has the rows, type and width the features say, every
video yields the frames its episode spans at their timestamps, and each refusal names the file,
the episode and the feature, and what to do (a `SourceError`).
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image, UnidentifiedImageError

from pipeline.errors import SourceError, os_error_message
from pipeline.sources.lerobot import layout as lr

T = TypeVar("T")
NUMERIC = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16",
           "uint32", "bool")  # fmt: skip
MAX_FPS = 1000.0
MAX_SIDE = 8192  # an image or video side, as `--size` allows
MAX_WIDTH = 65536  # a numeric feature's values per frame
MAX_EPISODES = 10_000_000
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,199}$")  # a feature key as a store array name
REBUILD = "fetch the dataset again or re-record it"


@dataclass(frozen=True)
class Feature:
    key: str
    dtype: str  # video, image or a numpy dtype name
    shape: tuple[int, ...]
    depth_map: bool = False


@dataclass
class Episode:
    index: int
    length: int
    start: int  # dataset_from_index
    tasks: list[str]
    data_file: Path
    videos: dict[str, tuple[Path, float]]  # key -> (file, from_timestamp)


@dataclass
class Dataset:
    root: Path
    info: dict[str, Any]
    fps: float
    features: dict[str, Feature]
    episodes: list[Episode]

    def keys(self, *dtypes: str) -> list[str]:
        return [k for k, f in self.features.items() if f.dtype in dtypes]

    @property
    def numeric(self) -> list[str]:
        return [
            k
            for k, f in self.features.items()
            if f.dtype in NUMERIC and k not in lr.DEFAULT_FEATURES
        ]


def _json(path: Path, root: Path) -> Any:
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise SourceError(
            f"{root}: not a LeRobot v3 dataset (no {path.relative_to(root)})"
        ) from None
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise SourceError(f"{path}: cannot be read as JSON ({_first(exc)}); {REBUILD}") from None


def _first(exc: BaseException) -> str:
    """What went wrong in a few words; an OSError's errno in words, without its number."""
    if isinstance(exc, OSError) and exc.errno and exc.strerror:
        return os_error_message(OSError(exc.errno, exc.strerror))
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _feature(key: Any, ft: Any, where: Path) -> Feature:
    if not isinstance(key, str) or not NAME.match(key):
        raise SourceError(f"{where}: feature name {_short(key)} cannot name a store array")
    if not isinstance(ft, dict):
        raise SourceError(f"{where}: feature {key} is {_short(ft)}; expected a mapping")
    dtype, shape = ft.get("dtype"), ft.get("shape")
    if dtype not in ("video", "image", "string", "language", *NUMERIC):
        raise SourceError(f"{where}: feature {key} has dtype {_short(dtype)}, which is not read")
    if not (
        isinstance(shape, list)
        and 0 < len(shape) <= 3
        and all(type(s) is int and 0 < s <= MAX_WIDTH for s in shape)
    ):
        raise SourceError(f"{where}: feature {key} has shape {_short(shape)}; expected 1-3 sides")
    if dtype in ("video", "image") and (
        len(shape) != 3 or shape[2] not in (1, 3) or max(shape[:2]) > MAX_SIDE
    ):
        raise SourceError(
            f"{where}: feature {key} is a {dtype} of shape {shape}; expected (height, width, 1 "
            f"or 3), sides at most {MAX_SIDE}"
        )
    if dtype in NUMERIC and (len(shape) != 1 or shape[0] > MAX_WIDTH):
        raise SourceError(f"{where}: feature {key} has shape {shape}; only vectors are read")
    info = ft.get("info")
    depth = isinstance(info, dict) and bool(
        info.get("is_depth_map") or info.get("video.is_depth_map")
    )
    return Feature(key, str(dtype), tuple(shape), depth)


def _template(info: dict[str, Any], name: str, root: Path, where: Path) -> str | None:
    value = info.get(name)
    if value is None and name == "video_path":
        return None
    if not isinstance(value, str) or not value:
        raise SourceError(f"{where}: {name} is {_short(value)}; expected a path template")
    return value


def inside(root: Path, template: str, where: Path, **names: Any) -> Path:
    """The file a path template names, refused when it would leave the dataset's folder."""
    try:
        rel = template.format(**names)
    except (KeyError, IndexError, ValueError, AttributeError) as exc:
        raise SourceError(f"{where}: path template {_short(template)}: {_first(exc)}") from None
    path = (root / rel).resolve()
    if root.resolve() not in path.parents:
        raise SourceError(f"{where}: {_short(rel)} lies outside the dataset folder {root}")
    return path


def _int(row: dict[str, Any], key: str, where: str) -> int:
    value = row.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise SourceError(f"{where}: {key} is {_short(value)}; expected a whole number >= 0")
    return value


def _float(row: dict[str, Any], key: str, where: str) -> float:
    value = row.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SourceError(f"{where}: {key} is {_short(value)}; expected a time in seconds")
    if value < 0:
        raise SourceError(f"{where}: {key} is {value}; a time cannot be negative")
    return float(value)


def arrow(path: Path, what: str, read: Callable[[], T]) -> T:
    """A pyarrow read, its errors as one line naming the file."""
    try:
        return read()
    except FileNotFoundError:
        raise SourceError(f"{path}: missing ({what}); {REBUILD}") from None
    except (pa.ArrowException, OSError, ValueError, TypeError, KeyError, IndexError) as exc:
        raise SourceError(f"{path}: cannot read {what} ({_first(exc)}); {REBUILD}") from None


def open_dataset(root: Path) -> Dataset:
    """The folder's metadata, checked: version, fps, features, episodes in order."""
    if not root.is_dir():
        raise SourceError(
            f"{root}: not a folder; a LeRobot dataset is a folder with meta/info.json"
        )
    where = root / lr.INFO
    info = _json(where, root)
    if not isinstance(info, dict):
        raise SourceError(f"{where}: holds {_short(info)}; expected a mapping")
    version = info.get("codebase_version")
    if not isinstance(version, str) or not version.startswith("v3."):
        raise SourceError(
            f"{where}: codebase_version {_short(version)}; this reads LeRobot v3 datasets "
            "(convert older ones with lerobot's convert_dataset_v21_to_v30)"
        )
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not 0 < fps <= MAX_FPS:
        raise SourceError(f"{where}: fps is {_short(fps)}; expected a rate in (0, {MAX_FPS:g}]")
    raw = info.get("features")
    if not isinstance(raw, dict):
        raise SourceError(f"{where}: features is {_short(raw)}; expected a mapping")
    features = {str(k): _feature(k, v, where) for k, v in raw.items()}
    for key in ("episode_index", "frame_index", "index"):
        if key not in features:
            raise SourceError(f"{where}: has no {key} feature; not a LeRobot v3 dataset")
    if lr.ACTION not in features or features[lr.ACTION].dtype not in NUMERIC:
        raise SourceError(
            f"{where}: has no numeric 'action' feature; an imported store needs actions"
        )
    data_t = _template(info, "data_path", root, where)
    video_t = _template(info, "video_path", root, where)
    videos = [k for k, f in features.items() if f.dtype == "video"]
    if videos and video_t is None:
        raise SourceError(f"{where}: has video features but no video_path")
    assert data_t is not None
    episodes = _episodes(root, where, data_t, video_t, videos)
    total = info.get("total_episodes")
    if total is not None and total != len(episodes):
        raise SourceError(
            f"{where}: total_episodes is {_short(total)} but meta/episodes lists "
            f"{len(episodes)}; {REBUILD}"
        )
    return Dataset(root, info, float(fps), features, episodes)


def _episodes(
    root: Path, where: Path, data_t: str, video_t: str | None, videos: list[str]
) -> list[Episode]:
    files = sorted((root / lr.EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise SourceError(f"{root}: has no {lr.EPISODES_DIR}/chunk-*/file-*.parquet; {REBUILD}")
    rows: list[dict[str, Any]] = []
    for f in files:
        rows += arrow(f, "the episodes", lambda f=f: _episode_rows(f))  # type: ignore[misc]
        if len(rows) > MAX_EPISODES:
            raise SourceError(f"{root}: lists more than {MAX_EPISODES} episodes")
    if not rows:
        raise SourceError(f"{root}: its episode files list no episode")
    out: list[Episode] = []
    end = 0
    for row in sorted(rows, key=_order):
        label = f"{root}: episode {row.get('episode_index')!r}"
        index = _int(row, "episode_index", label)
        if index != len(out):
            raise SourceError(
                f"{root}: episodes are not 0, 1, 2, ...: episode {len(out)} is missing"
            )
        length = _int(row, "length", label)
        start, stop = _int(row, "dataset_from_index", label), _int(row, "dataset_to_index", label)
        if length == 0 or stop - start != length or start != end:
            raise SourceError(
                f"{label}: length {length} and rows {start}:{stop} do not follow the previous "
                f"episode (which ended at {end}); {REBUILD}"
            )
        end = stop
        tasks = row.get("tasks")
        if not isinstance(tasks, list) or not all(isinstance(t, str) for t in tasks):
            raise SourceError(f"{label}: tasks is {_short(tasks)}; expected a list of texts")
        data = inside(
            root,
            data_t,
            where,
            chunk_index=_int(row, "data/chunk_index", label),
            file_index=_int(row, "data/file_index", label),
        )
        spans: dict[str, tuple[Path, float]] = {}
        for key in videos:
            assert video_t is not None
            p = f"videos/{key}/"
            path = inside(
                root,
                video_t,
                where,
                video_key=key,
                chunk_index=_int(row, p + "chunk_index", label),
                file_index=_int(row, p + "file_index", label),
            )
            spans[key] = (path, _float(row, p + "from_timestamp", label))
        out.append(Episode(index, length, start, tasks, data, spans))
    return out


def _episode_rows(path: Path) -> list[dict[str, Any]]:
    table = pq.read_table(path)
    return table.select([c for c in table.column_names if not c.startswith("stats/")]).to_pylist()


def _order(row: dict[str, Any]) -> int:
    index = row.get("episode_index")
    return index if isinstance(index, int) and not isinstance(index, bool) else -1


def numeric(table: pa.Table, ft: Feature, where: str) -> np.ndarray:
    """A numeric column as (T,) or (T, D), as its feature says."""
    column = table.column(ft.key).combine_chunks()
    width = ft.shape[0]
    n = len(column)
    if pa.types.is_list(column.type) or pa.types.is_large_list(column.type):
        lengths = column.value_lengths().to_numpy(zero_copy_only=False)
        if column.null_count or (lengths != width).any():
            raise SourceError(f"{where}: {ft.key} rows are not all {width} values long")
        values = column.flatten()
    elif pa.types.is_fixed_size_list(column.type):
        if column.type.list_size != width or column.null_count:
            raise SourceError(f"{where}: {ft.key} rows are not all {width} values long")
        values = column.flatten()
    else:
        if width != 1:
            raise SourceError(f"{where}: {ft.key} holds single values; its feature says {width}")
        values = column
    if values.null_count or not (
        pa.types.is_integer(values.type)
        or pa.types.is_floating(values.type)
        or pa.types.is_boolean(values.type)
    ):
        raise SourceError(f"{where}: {ft.key} holds {values.type} with nulls or non-numbers")
    arr = np.asarray(values.to_numpy(zero_copy_only=False))
    return arr.reshape(n, width) if ft.shape != (1,) else arr.reshape(n)


def images(table: pa.Table, ft: Feature, where: str) -> np.ndarray:
    """An image column (HF `Image`: struct of bytes and path) decoded: (T, H, W, 3) uint8 for
    RGB features, (T, H, W) in the file's own type (uint8 grey, float32 depth ...) otherwise."""
    column = table.column(ft.key).combine_chunks()
    if not pa.types.is_struct(column.type) or column.type.get_field_index("bytes") < 0:
        raise SourceError(f"{where}: {ft.key} is {column.type}, not images stored in the file")
    blobs = column.field("bytes").to_pylist()
    h, w, c = ft.shape
    frames: list[np.ndarray] = []
    for i, blob in enumerate(blobs):
        if not isinstance(blob, bytes):
            raise SourceError(f"{where}: {ft.key} frame {i} has no image bytes (a path only)")
        try:
            with Image.open(io.BytesIO(blob)) as im:
                if im.size[0] > MAX_SIDE or im.size[1] > MAX_SIDE:
                    raise ValueError(f"{im.size[0]}x{im.size[1]} pixels")
                arr = np.asarray(im.convert("RGB") if c == 3 else im)
        except UnidentifiedImageError:
            raise SourceError(f"{where}: {ft.key} frame {i} is no image PIL can read") from None
        except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
            raise SourceError(f"{where}: {ft.key} frame {i} is no image ({_first(exc)})") from None
        arr = arr[..., 0] if arr.ndim == 3 and c == 1 else arr
        if arr.shape[:2] != (h, w) or (c == 3) != (arr.ndim == 3):
            raise SourceError(
                f"{where}: {ft.key} frame {i} is {arr.shape}; its feature says {ft.shape}"
            )
        frames.append(arr)
    dtypes = {f.dtype for f in frames}
    if len(dtypes) > 1:
        raise SourceError(f"{where}: {ft.key} frames mix pixel types ({sorted(map(str, dtypes))})")
    return np.stack(frames)


def decode_video(ds: Dataset, ep: Episode, ft: Feature, where: str) -> np.ndarray:
    """The episode's (T, H, W, 3) uint8 frames of a video feature: its file from the
    episode's `from_timestamp`, one frame per 1/fps, each within half a frame of its time."""
    path, start = ep.videos[ft.key]
    h, w, _ = ft.shape
    half = 0.5 / ds.fps
    out = np.empty((ep.length, h, w, 3), np.uint8)
    k = 0
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise SourceError(f"{path}: has no video stream ({where}, {ft.key})")
            stream = container.streams.video[0]
            if stream.time_base is not None and start > 0:
                container.seek(int(max(0.0, start - half) / stream.time_base), stream=stream)
            for frame in container.decode(stream):
                t = frame.time
                if t is None or t < start - half:
                    continue
                want = start + k / ds.fps
                if abs(t - want) > half:
                    raise SourceError(
                        f"{path}: {where}, {ft.key}: frame {k} is at {t:.4f} s, expected "
                        f"{want:.4f} s (fps {ds.fps:g}); {REBUILD}"
                    )
                if (frame.height, frame.width) != (h, w):
                    raise SourceError(
                        f"{path}: frames are {frame.height}x{frame.width}; {ft.key}'s feature "
                        f"says {h}x{w}"
                    )
                out[k] = frame.to_ndarray(format="rgb24")
                k += 1
                if k == ep.length:
                    break
    except FileNotFoundError:
        raise SourceError(f"{path}: missing ({where}, {ft.key}); {REBUILD}") from None
    except av.FFmpegError as exc:  # its text repeats the path and the errno: say what
        why = exc.strerror or type(exc).__name__
        raise SourceError(f"{path}: cannot decode ({why}); {REBUILD}") from None
    except OSError as exc:
        raise SourceError(f"{path}: cannot read ({_first(exc)}); {REBUILD}") from None
    except ValueError as exc:
        raise SourceError(f"{path}: cannot decode ({_first(exc)}); {REBUILD}") from None
    if k < ep.length:
        raise SourceError(
            f"{path}: {where}, {ft.key}: the video holds {k} of the episode's {ep.length} "
            f"frames; {REBUILD}"
        )
    return out
