"""What determines a model stage's result for one episode: the feature cache's key, once.

An episode's depth or masks are fixed by (docs/DESIGN.md, "What is reproducible"): its frames
(each covered camera's frame digest, `pipeline.store.cache`), the stage's params section (with
the batch size, which fixes the batches) and, for masks, the prompt; the models' files (the
weights' sha256 the stores record, and their configs); torch's thread count (`model_threads`);
the feature code and the libraries it runs on; and the device (CPU kind or GPU), since another
CPU's kernels round differently. The key is a sha256 of all of it, so one rule serves a resumed
run, a grown source, and a teammate's cache alike; a teammate on another kind of machine misses
rather than mixing its bits into this machine's stores. `ray.*` (frames per task, actors) is
not in it: the stores are the same bytes whatever those are. Every entry's JSON record holds
the parts, so a miss can be explained by diffing two records.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.config import CacheConfig, RayConfig
from pipeline.execution import model_threads
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.models.loading import WEIGHT_FILES, Role, resolve_device
from pipeline.store import Store
from pipeline.store.cache import FeatureCache, Hit, episode_digests, key_of
from pipeline.store.digests import user_cache_dir

# The code that computes a result: editing any of it makes every entry a miss, as editing it
# re-runs the DVC stages (which also depend on code that cannot change a result).
FEATURE_CODE = (
    "pipeline.execution.work",  # how episodes are cut into batches
    "pipeline.features.channels",
    "pipeline.features.encoder",
    "pipeline.features.models.depth",
    "pipeline.features.models.grounded_sam2",
    "pipeline.features.models.loading",
    "pipeline.features.models.sam2_video",
    "pipeline.features.tracking",
    "pipeline.prompt",
    "pipeline.stages.tasks",
)
LIBRARIES = ("torch", "transformers", "tokenizers", "numpy", "pillow")


def cache_dir(cfg: CacheConfig) -> Path:
    """`cache.dir`, or the default under s2-pipeline's own cache folder."""
    return Path(cfg.dir).expanduser() if cfg.dir is not None else user_cache_dir() / "features"


def code_version() -> str:
    h = hashlib.sha256(__version__.encode())
    for name in FEATURE_CODE:
        file = importlib.import_module(name).__file__
        h.update(name.encode() + b"\0" + Path(str(file)).read_bytes())
    return h.hexdigest()


def _library(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def device_kind(device: str) -> dict[str, Any]:
    """The device a stage's models run on, as far as it changes the bits."""
    dev = resolve_device(device)
    if dev.type == "cuda":
        import torch

        return {"type": "cuda", "name": torch.cuda.get_device_name(dev), "cuda": torch.version.cuda}
    cpu = {"type": dev.type, "machine": platform.machine()}
    try:  # the CPU's model and instruction sets: what torch's kernels choose from
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        info: dict[str, str] = {}
        for name, _, value in (ln.partition(":") for ln in lines):  # the first CPU's lines
            info.setdefault(name.strip(), value.strip())
        flags = info.get("flags", "")
        cpu["model"] = info.get("model name", "")
        cpu["flags_sha256"] = hashlib.sha256(" ".join(sorted(flags.split())).encode()).hexdigest()
    except OSError:
        cpu["model"] = platform.processor()
    return cpu


def model_files(encoder: SpatialSemanticEncoder, role: Role) -> dict[str, str]:
    """A model folder's identity: its weights' sha256 (as the stores record it) and a sha256
    of its other files (configs, processor and tokenizer files), as DVC tracks the folder."""
    path = encoder.resolved(role).path
    h = hashlib.sha256()
    for f in sorted(p for p in path.iterdir() if p.is_file()):
        if f.name not in WEIGHT_FILES and f.suffix not in (".safetensors", ".bin"):
            h.update(f.name.encode() + b"\0" + f.read_bytes())
    weights = encoder.model_provenance(role)["weights_sha256"]
    return {"weights_sha256": str(weights), "files_sha256": h.hexdigest()}


@dataclass(frozen=True)
class StageKey:
    """One model stage's part of its episodes' keys, and where their entries live."""

    kind: str  # the store kind: "depth" or "mask"
    parts: dict[str, Any]
    root: Path

    def episode_records(self, store: Store, cameras: list[str]) -> list[dict[str, Any]]:
        """Each episode's whole key record: this stage's parts and its own frames."""
        digests = {c: episode_digests(store, c) for c in cameras}
        shapes = {c: list(store.array(c).shape[1:]) for c in cameras}
        out = []
        for i in range(store.n_episodes):
            sl = store.episode_slice(i)
            episode = {
                "frames": sl.stop - sl.start,
                "cameras": [[c, digests[c][i], shapes[c]] for c in cameras],
            }
            out.append({"stage": self.parts, "episode": episode})
        return out


def stage_key(
    kind: str,
    params: dict[str, Any],
    encoder: SpatialSemanticEncoder,
    roles: tuple[Role, ...],
    *,
    device: str,
    ray: RayConfig,
    cache: CacheConfig,
) -> StageKey | None:
    """The key of a stage computing `kind` with `params` and `encoder`'s models `roles`; None
    when `cache.enabled` is false."""
    if not cache.enabled:
        return None
    parts = {
        "kind": kind,
        "params": params,
        "models": {r: model_files(encoder, r) for r in roles},
        "threads": model_threads(ray),
        "code": code_version(),
        "libraries": {n: _library(n) for n in LIBRARIES},
        "device": device_kind(device),
    }
    return StageKey(kind, parts, cache_dir(cache))


@dataclass
class Plan:
    """Which episodes of a store the cache holds (checked entries) and which to compute."""

    cache: FeatureCache
    keys: list[str]
    records: list[dict[str, Any]]
    hits: dict[int, Hit] = field(default_factory=dict)

    @property
    def misses(self) -> list[int]:
        return [i for i in range(len(self.keys)) if i not in self.hits]


def plan(key: StageKey, store: Store, cameras: list[str], *, check: bool = True) -> Plan:
    """Look every episode of `store` up; `check` reads each entry whole (its sha256), else
    an entry's record counts (what a status line needs, cheaply)."""
    records = key.episode_records(store, cameras)
    keys = [key_of(r) for r in records]
    out = Plan(FeatureCache(key.root, key.kind), keys, records)
    for i, k in enumerate(keys):
        frames = records[i]["episode"]["frames"]
        if check:
            hit = out.cache.find(k, frames)
            if hit is not None:
                out.hits[i] = hit
        elif out.cache.has(k):
            out.hits[i] = Hit(out.cache, k, frames, [])
    return out


def to_compute(key: StageKey | None, store: Store, cameras: list[str]) -> tuple[int, int]:
    """(episodes to compute, episodes) of a model stage on `store` now, with the key its run
    would use: the cache's misses, from the entries' records (cheap; the status `s2 variant
    list` shows); every episode without a key (the cache off)."""
    if key is None:
        return store.n_episodes, store.n_episodes
    return len(plan(key, store, cameras, check=False).misses), store.n_episodes
