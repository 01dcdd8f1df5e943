"""`s2 cache push` / `pull` / `prune`: feature cache entries to and from the DVC remote.

Entries go under a `cache/` prefix of the project's DVC remote (`<remote>/cache/v1/<kind>/
<key[:2]>/<key>.{npz,json}`, the local layout), through DVC's own filesystem layer, so the
remote's URL, credentials and `endpointurl` (`.dvc/config`, `config.local`) serve both and
DVC's own objects (`<remote>/files/`) are never touched. Entries are immutable and named by
their content, so a copy is only of those missing on the other side, never an overwrite.
Every entry is checked before it is used: a local one before it is pushed, a fetched one (its
record's own checksum, then the `.npz`'s recorded sha256) before it is renamed into the cache,
record last; one that fails is refused and said in one line, the others go on.
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import config
from pipeline.errors import ConfigError, os_error_message
from pipeline.store.cache import FORMAT, FeatureCache

log = logging.getLogger(__name__)

PREFIX = "cache"  # beside DVC's `files/` on the remote
KINDS = ("depth", "mask")  # the kinds of entries the model stages keep


@dataclass
class SyncReport:
    """What a push or pull did: entries copied, already there, refused (one line each)."""

    action: str
    where: str
    copied: int = 0
    present: int = 0
    refused: list[str] = field(default_factory=list)

    def summary(self) -> str:
        verb = "pushed to" if self.action == "push" else "pulled from"
        text = f"{self.copied} entries {verb} {self.where}, {self.present} already there"
        return text + (f", {len(self.refused)} refused (damaged)" if self.refused else "")


@dataclass(frozen=True)
class Remote:
    """A DVC remote's filesystem and the path of its cache prefix."""

    name: str
    fs: Any  # dvc_objects.fs.FileSystem
    root: str  # <remote path>/cache

    def url(self, *parts: str) -> str:
        return str(self.fs.unstrip_protocol(self.fs.join(self.root, *parts)))

    def path(self, kind: str, key: str, suffix: str) -> str:
        return str(self.fs.join(self.root, f"v{FORMAT}", kind, key[:2], f"{key}{suffix}"))

    def keys(self, kind: str) -> set[str]:
        """The keys of `kind` whose record is on the remote (committed entries)."""
        base = self.fs.join(self.root, f"v{FORMAT}", kind)
        try:
            found = self.fs.find(base)
        except FileNotFoundError:
            return set()
        names = (str(p).rsplit("/", 1)[-1] for p in found)
        return {n[: -len(".json")] for n in names if n.endswith(".json") and len(n) == 69}


def open_remote(project: Path, name: str | None) -> Remote:
    """The DVC project's remote `name` (None: its default), as DVC itself opens it."""
    from dvc.exceptions import DvcException
    from dvc.repo import Repo

    if not (project / ".dvc").is_dir():
        raise ConfigError(f"{project}: not a DVC project (no .dvc folder); run this in one")
    try:
        with Repo(str(project)) as repo:
            remote = repo.cloud.get_remote(name, "cache push")
    except DvcException as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        first = first.split(". Create a default remote")[0]  # DVC's hint goes on a next line
        raise ConfigError(
            f"{project}: no DVC remote to use ({first}); add one (dvc remote add -d NAME URL) "
            "or name it with --remote"
        ) from None
    return Remote(remote.name, remote.fs, str(remote.fs.join(remote.path, PREFIX)))


def local_cache(params: config.Params) -> Iterator[FeatureCache]:
    from pipeline.stages.cache import cache_dir

    root = cache_dir(params.cache)
    for kind in KINDS:
        yield FeatureCache(root, kind)


def push(params: config.Params, remote: Remote) -> SyncReport:
    """Send the local entries the remote lacks, each checked first (`.npz`, then the record
    that commits it there)."""
    report = SyncReport("push", remote.url())
    for cache in local_cache(params):
        there = remote.keys(cache.kind)
        for key in cache.entries():
            if key in there:
                report.present += 1
                continue
            why = cache.check(key)
            if why is not None:
                _refuse(report, str(cache.path(key, ".npz")), why)
                continue
            remote.fs.makedirs(remote.fs.parent(remote.path(cache.kind, key, ".npz")))
            for suffix in (".npz", ".json"):
                remote.fs.put_file(
                    str(cache.path(key, suffix)), remote.path(cache.kind, key, suffix)
                )
            report.copied += 1
    return report


def pull(params: config.Params, remote: Remote) -> SyncReport:
    """Fetch the remote entries missing here into the cache's temporary folder and keep each
    only if it checks (`FeatureCache.adopt`)."""
    report = SyncReport("pull", remote.url())
    for cache in local_cache(params):
        if cache.broken:
            raise ConfigError(f"feature cache {cache.root}: cannot write there; see cache.dir")
        here = set(cache.entries())
        for key in sorted(remote.keys(cache.kind)):
            if key in here:
                report.present += 1
                continue
            token = secrets.token_hex(4)
            npz, rec = (cache.tmp / f"pull-{token}.{key}{s}" for s in (".npz", ".json"))
            try:
                remote.fs.get_file(remote.path(cache.kind, key, ".json"), str(rec))
                remote.fs.get_file(remote.path(cache.kind, key, ".npz"), str(npz))
                why = cache.adopt(key, npz, rec)
            except FileNotFoundError:
                why = "a file of it is missing"
            except OSError as exc:  # a folder where a file should be, a read cut short, ...
                why = os_error_message(exc)
            finally:
                for f in (npz, rec):  # a folder fetched where a file should be, too
                    with contextlib.suppress(OSError):
                        shutil.rmtree(f) if f.is_dir() and not f.is_symlink() else f.unlink()
            if why is not None:
                _refuse(report, remote.url(f"v{FORMAT}", cache.kind, key[:2], key), why)
                continue
            report.copied += 1
    return report


def _refuse(report: SyncReport, what: str, why: str) -> None:
    line = f"feature cache entry {what} is damaged ({why}): not {report.action}ed"
    log.warning("%s", line)
    report.refused.append(line)


def prune(params: config.Params, project: Path) -> tuple[int, int]:
    """Remove the local entries that no depth@ / segment@ stage of the DVC project at
    `project` names with `params` now (another prompt, other weights, episodes since
    removed); (removed, kept)."""
    from pipeline.stages.status import model_stage_inputs, named_keys

    with contextlib.chdir(project):  # params' paths are the project's, as its stages see them
        wanted = named_keys(params, model_stage_inputs(project))
    removed = kept = 0
    for cache in local_cache(params):
        for key in cache.entries():
            if key in wanted.get(cache.kind, set()):
                kept += 1
            else:
                cache.remove(key)
                removed += 1
    return removed, kept
