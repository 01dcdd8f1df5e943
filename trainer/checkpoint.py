"""Policy checkpoints: plain dicts of tensors and JSON-like data, never pickled objects.

A checkpoint holds the network's weights and their EMA, the optimiser and learning-rate
schedule (to resume), the normaliser, the experiment's config, the data it was trained on (store
provenance, split, channels, prompt and feature models) and the loss log. It is written with
`torch.save` and read only with `torch.load(weights_only=True)`, whose unpickler refuses any
Python object other than tensors and plain containers, so loading a file from elsewhere cannot
run code. `format` and `schema_version` say what it is; a reader refuses anything else.
"""

from __future__ import annotations

import os
import pickle
import uuid
import zipfile
from pathlib import Path
from typing import Any

import torch

from pipeline import __version__
from pipeline.errors import S2Error

FORMAT = "s2-diffusion-policy"
SCHEMA_VERSION = 1
FILENAME = "checkpoint.pt"  # inside models/<experiment>/


class CheckpointError(S2Error):
    """A checkpoint that is missing, damaged, of another version, or unsafe to load."""


def checkpoint_path(path: str | Path) -> Path:
    """A checkpoint file, or the folder (models/<experiment>) holding `checkpoint.pt`."""
    path = Path(path)
    return path / FILENAME if path.is_dir() else path


def save_checkpoint(state: dict[str, Any], path: Path) -> Path:
    """Write `state` with the format fields, atomically (a temporary sibling renamed)."""
    full = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "producer": {"name": "s2-pipeline", "version": __version__},
        **state,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial-{uuid.uuid4().hex[:8]}")
    try:
        torch.save(full, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint safely; CheckpointError naming the file and the fix otherwise."""
    path = checkpoint_path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint here; train one first (dvc repro train@NAME)")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path}: not a readable torch checkpoint (not the zip format torch.save writes)"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{path}: refused: it holds Python objects other than tensors and plain data, which "
            f"are never loaded (weights_only; {first[:160]}); only checkpoints the trainer "
            "wrote load"
        ) from None
    except Exception as exc:  # torch raises several types for a file that is not its zip format
        raise CheckpointError(
            f"{path}: not a readable torch checkpoint ({type(exc).__name__}: "
            f"{str(exc).strip().splitlines()[0][:160] if str(exc).strip() else 'damaged'})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}: not an s2-pipeline policy checkpoint (no {FORMAT!r} format)"
        )
    version = state.get("schema_version")
    if version != SCHEMA_VERSION:
        producer = (state.get("producer") or {}).get("version", "unknown")
        raise CheckpointError(
            f"{path}: checkpoint schema_version {version!r} (written by s2-pipeline {producer}); "
            f"this s2-pipeline reads version {SCHEMA_VERSION}: retrain it (dvc repro) or load it "
            "with the s2-pipeline that wrote it"
        )
    return state
