"""The frame digest rule, once, and s2-pipeline's own cache folder.

An episode's frames of one camera are named by a sha256 over its uint8 frames as a reader
decodes them, rows in order: the writer takes it at import for cameras stored losslessly
(`schema.FRAMES_DIGEST_PREFIX`), the feature cache (`pipeline.store.cache`) computes it from
the frames of other stores, and both give the same digest for the same frames. A module of its
own, small and stable: every stage that writes a store depends on it.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np


def user_cache_dir() -> Path:
    """s2-pipeline's own cache folder: $S2_CACHE_DIR, else $XDG_CACHE_HOME/s2-pipeline, else
    ~/.cache/s2-pipeline (the file digests of imports, and the default feature cache)."""
    root = os.environ.get("S2_CACHE_DIR")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache", "s2-pipeline")


def frames_hasher() -> Any:
    """The hash of the frame digest rule (sha256), fed rows in order."""
    return hashlib.sha256()


def frames_digest(blocks: Iterable[np.ndarray]) -> str:
    """The digest of one episode's frames of one camera, given as consecutive row blocks."""
    h = frames_hasher()
    for block in blocks:
        h.update(np.ascontiguousarray(block))
    return str(h.hexdigest())
