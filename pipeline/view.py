"""A store's episode in Rerun: RGB, mask, depth, detections, state and actions over time.

Laid out as LeRobot's dataset visualiser lays a dataset out (lerobot/scripts/
visualize_dataset.py): one image entity per camera (`<camera>/rgb`, `<camera>/mask`,
`<camera>/depth`, the detector's boxes and labels over the RGB as `<camera>/rgb/detections`),
one scalar entity per dimension of each per-frame vector (`action/0`, `robot0_eef_pos/2`, ...),
on a `frame_index` timeline (the frame within the episode) and a `timestamp` one (frame_index /
fps). The frames are read as `s2 preview` reads them (`pipeline.preview.PreviewSource`): the
RGB of a dataset or a mask/depth store comes from the imported store its provenance names;
the state and actions from the store itself or, for a mask or depth store, from that imported
store; the detections from a mask store or the mask store a dataset names.

rerun-sdk is an optional extra (`pip install 's2-pipeline[view]'`); only this module imports it.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import schema
from pipeline.errors import ConfigError
from pipeline.preview import PreviewSource
from pipeline.prompt import Prompt
from pipeline.store import Store
from pipeline.store.outputs import RECORDING, check_output, claim_output, is_recording

APPLICATION_ID = "s2-pipeline"
BLOCK = 64  # frames read and logged at a time: memory follows a block, not the episode
INSTALL = (
    "rerun-sdk is not installed: pip install 's2-pipeline[view]' (in a checkout: "
    ".venv/bin/pip install -e '.[view]')"
)


def rerun() -> Any:
    """The rerun module, or the one-line refusal saying how to install it."""
    try:
        import rerun as rr
    except ImportError:
        raise ConfigError(INSTALL) from None
    return rr


@dataclass
class Summary:
    """What a recording holds: frames logged per entity path."""

    episode: int
    frames: int
    entities: dict[str, int]


class ViewSource:
    """Everything behind one episode view: a `PreviewSource` per camera, the vectors and the
    detections, each from the store that holds it."""

    def __init__(self, path: Path, camera: str | None = None, imported: Path | None = None):
        first = PreviewSource(path, camera, imported)
        self.store = first.store
        cams = [first.camera] if camera is not None else first.cameras
        self.sources = [first] + [PreviewSource(path, c, imported) for c in cams[1:]]
        kind = self.store.kind
        self.vector_store = self.store if kind in ("imported", "dataset") else first.rgb_store
        self.vectors = self.vector_store.vectors() if self.vector_store is not None else []
        self.mask_store = self.store if kind == "mask" else None
        if kind == "dataset" and (where := self.store.input_path("mask")) is not None:
            self.mask_store = Store(where, "mask")
        self.classes: tuple[str, ...] = ()
        if self.mask_store is not None and self.mask_store.attrs.get("prompt"):
            self.classes = Prompt.parse(self.mask_store.attrs["prompt"]).classes
        self.notes = first.notes

    def detections(self, camera: str, rows: slice) -> dict[str, np.ndarray] | None:
        """The detector's boxes, scores, labels and counts of `rows`, or None where the store
        behind the view has none for `camera`."""
        if self.mask_store is None:
            return None
        keys = schema.detection_keys(camera)
        have = set(self.mask_store.data_keys())
        if not all(k in have for k in keys.values()):
            return None
        return {n: self.mask_store.read_rows(k, rows) for n, k in keys.items()}

    def label(self, index: int, score: float) -> str:
        name = self.classes[index] if 0 <= index < len(self.classes) else f"class {index}"
        return f"{name} {score:.2f}"


def check_episode(store: Store, episode: int) -> None:
    if not 0 <= episode < store.n_episodes:
        raise ConfigError(f"--episode {episode}: {store.path} has {store.n_episodes} episodes")


def _inputs(view: ViewSource) -> list[Path]:
    stores = [view.store, view.vector_store, view.mask_store]
    stores += [s.rgb_store for s in view.sources]
    return [s.path for s in stores if s is not None]


def check_save(view: ViewSource, out: Path, force: bool) -> None:
    """The output rules for a recording (`check_output`): an .rrd, not an input, an existing
    file only with `force` and only if it is a Rerun recording, into a folder that exists."""
    if out.suffix.lower() != ".rrd":
        raise ConfigError(f"--save {out}: a Rerun recording is an .rrd file")
    if out.is_dir():
        raise ConfigError(f"--save {out}: is a folder; give a file name such as {out / 'v.rrd'}")
    if not out.parent.is_dir():
        raise ConfigError(f"--save {out}: folder {out.parent} does not exist")
    check_output(out, inputs=_inputs(view), force=force, owned=is_recording, what=RECORDING)


def log_episode(rec: Any, view: ViewSource, episode: int, fps: float) -> Summary:
    """Log episode `episode` into the recording stream `rec`."""
    rr = rerun()
    store = view.store
    check_episode(store, episode)
    sl = store.episode_slice(episode)
    counts: dict[str, int] = {}

    def log(entity: str, value: Any) -> None:
        rec.log(entity, value)
        counts[entity] = counts.get(entity, 0) + 1

    name = store.episode_names[episode] or f"episode {episode}"
    text = f"{store.path} ({store.kind}), {name}" + "".join(f"\n{n}" for n in view.notes)
    rec.log("store", rr.TextDocument(text), static=True)
    for start in range(sl.start, sl.stop, BLOCK):
        rows = slice(start, min(sl.stop, start + BLOCK))
        indices = list(range(rows.start, rows.stop))
        panels = [(s.camera, s.panels(indices)) for s in view.sources]
        dets = {s.camera: view.detections(s.camera, rows) for s in view.sources}
        vectors = (
            {k: view.vector_store.read_rows(k, rows) for k in view.vectors}
            if view.vector_store is not None
            else {}
        )
        for j, i in enumerate(indices):
            t = i - sl.start
            rec.set_time("frame_index", sequence=t)
            rec.set_time("timestamp", duration=t / fps)
            for cam, p in panels:
                if p.rgb is not None:
                    log(f"{cam}/rgb", rr.Image(p.rgb[j]))
                if p.mask is not None:
                    mask = (np.clip(p.mask[j], 0, 1) * 255).astype(np.uint8)
                    log(f"{cam}/mask", rr.Image(mask, color_model="L"))
                if p.depth is not None:
                    log(f"{cam}/depth", rr.DepthImage(p.depth[j].astype(np.float32), meter=1.0))
                det = dets[cam]
                if det is not None:
                    # The count as stored bounds the boxes shown, never past the K stored;
                    # a box with a non-finite corner cannot be drawn and is left out.
                    n = min(max(int(det["count"][j]), 0), det["boxes"].shape[1])
                    xyxy = det["boxes"][j, :n].astype(np.float32)
                    keep = np.flatnonzero(np.isfinite(xyxy).all(axis=1))
                    labels = [
                        view.label(int(det["labels"][j, k]), float(det["scores"][j, k]))
                        for k in keep
                    ]
                    boxes = rr.Boxes2D(
                        array=xyxy[keep],
                        array_format=rr.Box2DFormat.XYXY,
                        labels=labels,
                        class_ids=det["labels"][j, keep].astype(np.int64),
                    )
                    log(f"{cam}/rgb/detections", boxes)
            for key, v in vectors.items():
                row = np.atleast_1d(v[j]).astype(np.float64)
                for d, x in enumerate(row):
                    log(f"{key}/{d}", rr.Scalars(float(x)))
    return Summary(episode, sl.stop - sl.start, counts)


def save(
    view: ViewSource, out: Path, episode: int, fps: float = 10.0, *, force: bool = False
) -> Summary:
    """Episode `episode` as a Rerun recording at `out`, written through a partial sibling and
    renamed into place under the output's lock (`claim_output`): no half-written recording."""
    rr = rerun()
    check_episode(view.store, episode)
    check_save(view, out, force)
    claim = claim_output(
        out, inputs=_inputs(view), force=force, owned=is_recording, what=RECORDING, suffix=".rrd"
    )
    with claim:
        rec = rr.RecordingStream(APPLICATION_ID, make_default=False)
        rec.save(claim.tmp)
        try:
            summary = log_episode(rec, view, episode, fps)
            rec.flush()
        finally:
            rec.disconnect()  # closes the file: the rename takes a whole recording
        claim.commit()
    return summary


NO_VIEWER = "use --save OUT.rrd and open it with `rerun OUT.rrd` where there is a display"


def check_display() -> None:
    """The viewer is a window: on Linux without X11 or Wayland it cannot start, and Rerun
    would only say so after seconds of failed connections."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise ConfigError(f"no display for the Rerun viewer (DISPLAY is not set); {NO_VIEWER}")


def spawn(view: ViewSource, episode: int, fps: float = 10.0) -> Summary:
    """Episode `episode` in a Rerun viewer this starts (`rerun` on PATH, from rerun-sdk)."""
    rr = rerun()
    check_episode(view.store, episode)
    check_display()
    rec = rr.RecordingStream(APPLICATION_ID, make_default=False)
    try:
        rec.spawn()
        summary = log_episode(rec, view, episode, fps)
        rec.flush()
    except (RuntimeError, OSError) as e:  # the viewer did not start, or went away
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ConfigError(f"the Rerun viewer is not reachable ({first}); {NO_VIEWER}") from None
    return summary
