"""Finding model weights offline, loading them, and fingerprinting them.

A model is a local directory or a Hugging Face id + revision. Loading never touches the network:
a directory is used as it is, an id is looked up in the Hugging Face cache only
(`local_files_only`), so `HF_HUB_OFFLINE` is respected trivially and a missing model fails fast
with a message naming it and the command that fetches it. Only `download` goes online.
Tiny smoke models (`s2 models tiny`) are ordinary directories plus a marker file, so they load
through exactly this code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import torch

from pipeline.config import ModelRef, ModelsConfig
from pipeline.errors import ModelError

log = logging.getLogger(__name__)

Role = Literal["detector", "segmenter", "depth"]
ROLES: tuple[Role, ...] = ("detector", "segmenter", "depth")
SMOKE_MARKER = "s2_smoke_model.json"  # written by `s2 models tiny`; its presence marks a dir
WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin")
FETCH_HINT = "run `s2 models download` where a network exists, or `s2 models tiny DIR` for smoke"

T = TypeVar("T")


@dataclass(frozen=True)
class ResolvedModel:
    """Where a model's files are, and what it is for provenance."""

    role: Role
    id: str
    revision: str | None  # None for a local directory
    path: Path
    smoke: bool


def _looks_like_dir(model_id: str) -> bool:
    return model_id.startswith(("/", "./", "../", "~")) or Path(model_id).expanduser().is_dir()


def model_ref(models: ModelsConfig, role: Role) -> ModelRef:
    """The reference for `role`, with `models.dir` (a folder of role subdirectories) first."""
    if models.dir is not None:
        return ModelRef(str(Path(models.dir) / role), "local")
    ref: ModelRef = getattr(models, role)
    return ref


def absolute(models: ModelsConfig) -> ModelsConfig:
    """The same models with local folders as absolute paths, for workers that run elsewhere
    (a Ray worker's current folder is not the driver's)."""
    changes: dict[str, Any] = {}
    if models.dir is not None:
        changes["dir"] = str(Path(models.dir).expanduser().resolve())
    for role in ROLES:
        ref: ModelRef = getattr(models, role)
        if _looks_like_dir(ref.id):
            changes[role] = ModelRef(str(Path(ref.id).expanduser().resolve()), ref.revision)
    return dataclasses.replace(models, **changes)


def resolve(models: ModelsConfig, role: Role) -> ResolvedModel:
    """Locate `role`'s files without the network; ModelError naming it and the fix otherwise."""
    ref = model_ref(models, role)
    if models.dir is not None or _looks_like_dir(ref.id):
        path = Path(ref.id).expanduser()
        if not path.is_dir():
            raise ModelError(f"{role} model directory {path} does not exist; {FETCH_HINT}")
        revision = None
    else:
        from huggingface_hub import snapshot_download

        try:
            path = Path(snapshot_download(ref.id, revision=ref.revision, local_files_only=True))
        except Exception:  # hub raises several types for "not in the cache"
            raise ModelError(
                f"{role} model {ref.id}@{ref.revision} is not in the Hugging Face cache "
                f"({os.environ.get('HF_HUB_CACHE') or '~/.cache/huggingface/hub'}); {FETCH_HINT}"
            ) from None
        revision = ref.revision
    check_files(path, role, ref.id)
    return ResolvedModel(
        role=role, id=ref.id, revision=revision, path=path, smoke=(path / SMOKE_MARKER).is_file()
    )


def check_files(path: Path, role: str, name: str) -> None:
    """A model directory needs a config and weights; say which is missing."""
    if not (path / "config.json").is_file():
        raise ModelError(f"{role} model {name}: {path} has no config.json; {FETCH_HINT}")
    if not any((path / f).is_file() for f in WEIGHT_FILES):
        raise ModelError(
            f"{role} model {name}: {path} has no weights "
            f"({' or '.join(WEIGHT_FILES)}); {FETCH_HINT}"
        )


def load(what: str, model: ResolvedModel, fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Call a `from_pretrained`-style loader; any failure becomes a ModelError naming the model."""
    try:
        return fn(str(model.path), *args, **kwargs)
    except ModelError:
        raise
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(
            f"{model.role} model {model.id}: cannot load its {what} from {model.path} "
            f"(corrupt or incomplete? {first[:300]}); {FETCH_HINT}"
        ) from None


def weights_sha256(path: Path) -> str:
    """One sha256 over the weight files (name + bytes), so provenance pins the exact weights."""
    files = sorted(p for p in path.iterdir() if p.suffix in (".safetensors", ".bin"))
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.name.encode())
        with f.open("rb") as fh:
            while block := fh.read(1 << 22):
                digest.update(block)
    return digest.hexdigest()


def resolve_device(name: str) -> torch.device:
    """`auto` is CUDA when present, else CPU; anything else is taken as a torch device string."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ModelError(
            f"device {name!r} is not a torch device (use auto, cpu, cuda, cuda:N)"
        ) from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ModelError(f"device {name!r} asked for, but CUDA is not available here")
    return device


def read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path}: not readable JSON ({exc}); {FETCH_HINT}") from None
    if not isinstance(data, dict):
        raise ModelError(f"{path}: expected a JSON object; {FETCH_HINT}")
    return data


def download(models: ModelsConfig, dir: Path | None = None) -> list[Path]:
    """Fetch the three models from the Hub (the only online step); into `dir/<role>` if given."""
    from huggingface_hub import snapshot_download

    if models.dir is not None and dir is None:
        dir = Path(models.dir)
    paths = []
    for role in ROLES:
        ref: ModelRef = getattr(models, role)
        if _looks_like_dir(ref.id):
            log.info("%s: %s is a local directory; nothing to download", role, ref.id)
            paths.append(Path(ref.id))
            continue
        target = None if dir is None else str(dir / role)
        try:
            got = snapshot_download(ref.id, revision=ref.revision, local_dir=target)
        except Exception as exc:
            raise ModelError(
                f"{role} model {ref.id}@{ref.revision}: download failed ({exc}); is there a "
                "network, and is HF_HUB_OFFLINE unset?".replace("\n", " ")
            ) from None
        paths.append(Path(got))
    return paths
