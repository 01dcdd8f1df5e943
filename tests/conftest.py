"""Shared fixtures: small sample files, a robomimic-file builder, an in-process CLI runner and a
private digest cache per test."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.config import Hdf5SourceConfig, parse_section
from pipeline.features.models.tiny import write_tiny_models
from pipeline.samples.hdf5 import write_sample_hdf5

REPO = Path(__file__).resolve().parents[1]
# Real third-party files (see PROVENANCE.md there); CI lays shared/ beside the checkout.
REALDATA = Path(os.environ.get("S2_REALDATA", REPO.parent / "shared" / "realdata"))
needs_realdata = pytest.mark.skipif(
    not REALDATA.is_dir(), reason=f"{REALDATA} not present (set S2_REALDATA)"
)


def pytest_configure(config: pytest.Config) -> None:
    """Ray 2.61 clusters use token authentication by default, and `ray start` refuses to start
    without a token (only a local `ray.init()` makes one, in ~/.ray). The run gets a token of
    its own, so it passes on a machine that never ran Ray and leaves ~/.ray untouched; every
    client (in-process, stage scripts, `dvc repro`) inherits RAY_AUTH_TOKEN_PATH. Likewise the
    caches (file digests, per-episode features) of work done outside a test function
    (session and module fixtures) go to a folder of the run's own, never ~/.cache."""
    caches = Path(tempfile.mkdtemp(prefix="s2-test-cache-"))
    os.environ["S2_CACHE_DIR"] = str(caches)
    # Ray Data's usage-collection actor is started in every cluster a driver uses unless
    # usage stats are off, and on 2 shared cores it was seen spinning at 90% of a core.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    config.add_cleanup(lambda: shutil.rmtree(caches, ignore_errors=True))
    if "RAY_AUTH_TOKEN_PATH" in os.environ:
        return
    folder = Path(tempfile.mkdtemp(prefix="s2-ray-token-"))
    token = folder / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    config.add_cleanup(lambda: shutil.rmtree(folder, ignore_errors=True))


LAST = ("tests/execution/test_no_shared_disk.py",)  # leaves its driver so that later tests'
# caplog hears nothing (found, not yet understood: see the session note on #22); run it last


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: item.nodeid.startswith(LAST))  # stable: the rest keep order


@pytest.fixture(autouse=True)
def _logging_as_it_was() -> Iterator[None]:
    """Each test leaves the loggers as it found them (levels, disabled, propagate, handlers):
    a Ray driver or a command run in-process changes them, and a later test that reads its
    warnings from `caplog` would hear nothing."""
    import logging

    names = [None, *logging.root.manager.loggerDict]
    loggers = [logging.getLogger(n) for n in names]
    saved = [(lg, lg.level, lg.disabled, lg.propagate, list(lg.handlers)) for lg in loggers]
    yield
    for lg, level, disabled, propagate, handlers in saved:
        lg.setLevel(level)
        lg.disabled, lg.propagate = disabled, propagate
        lg.handlers[:] = handlers


@pytest.fixture(autouse=True)
def _private_digest_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Imports cache file digests (pipeline.sources.digest): keep each test's cache its own."""
    monkeypatch.setenv("S2_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="session")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Tiny random models of the three real classes (`s2 models tiny`), built once per run."""
    out = tmp_path_factory.mktemp("models")
    write_tiny_models(out)
    return out


@pytest.fixture(scope="session")
def trainer_stores(tmp_path_factory: pytest.TempPathFactory, tiny: Path) -> Any:
    """The trainer tests' imported, feature and dataset stores (`tests.trainer_stores`), built
    once per run by whichever test module asks first."""
    from tests.trainer_stores import session_stores

    return session_stores(tmp_path_factory.getbasetemp(), tiny)


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """Tiny ops on a shared 2-core machine: one torch thread is faster and steadier."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def sample_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small RoboCasa-layout sample: 3 demos of 12 steps."""
    path = tmp_path_factory.mktemp("sample") / "rice.hdf5"
    write_sample_hdf5(path, instance="rice", demos=3, seed=3, frames=12)
    return path


def write_robomimic(
    path: Path,
    demos: dict[str, dict[str, Any]],
    *,
    masks: dict[str, list[str]] | None = None,
    env_args: dict[str, Any] | None = None,
    compression: str | None = None,
) -> Path:
    """Write a robomimic-schema file: demos[name] = {"obs": {key: array}, "actions": array,
    "lang": optional instruction}."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if env_args is not None:
            data.attrs["env_args"] = json.dumps(env_args)
        for name, demo in demos.items():
            g = data.create_group(name)
            for key, value in demo.get("obs", {}).items():
                g.create_dataset(f"obs/{key}", data=value, compression=compression)
            if "actions" in demo:
                g.create_dataset("actions", data=demo["actions"])
            if "lang" in demo:
                g.attrs["ep_meta"] = json.dumps({"lang": demo["lang"]})
        for key, names in (masks or {}).items():
            f.create_dataset(f"mask/{key}", data=np.array(names, dtype="S"))
    return path


def random_demo(
    rng: np.random.Generator,
    n: int,
    *,
    cams: tuple[str, ...] = ("agentview_image",),
    size: int = 8,
    lang: str | None = None,
) -> dict[str, Any]:
    demo: dict[str, Any] = {
        "obs": {c: rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) for c in cams},
        "actions": rng.normal(size=(n, 7)),
    }
    demo["obs"]["robot0_eef_pos"] = rng.normal(size=(n, 3))
    demo["obs"]["object"] = rng.normal(size=(n, 10)).astype(np.float32)
    if lang is not None:
        demo["lang"] = lang
    return demo


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., tuple[int, str, str]]:
    """Run `s2 ARGS...` in-process; return (exit status, stdout, stderr)."""

    def run(*args: str | Path) -> tuple[int, str, str]:
        rc = main([str(a) for a in args])
        out = capsys.readouterr()
        return rc, out.out, out.err

    return run


@pytest.fixture(scope="session")
def ray_head() -> Iterator[Any]:
    """One Ray cluster (a head with 2 CPUs on 127.0.0.1) for the whole test run, stopped by pid.

    Stage subprocesses reach it through RAY_ADDRESS, in-process code through its address."""
    from tests.ray_cluster import RayCluster

    cluster = RayCluster(head_cpus=2)
    try:
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture(scope="session")
def fuzz_pool(tmp_path_factory: pytest.TempPathFactory):
    """Warm worker processes that run `s2` commands on damaged inputs (tests/fuzz.py)."""
    from tests.fuzz import Pool

    root = tmp_path_factory.mktemp("fuzz")
    env = {**os.environ, "S2_CACHE_DIR": str(root / "cache"), "TQDM_DISABLE": "1"}
    pool = Pool(2, env, root)
    yield pool
    pool.close()


def pytest_terminal_summary(terminalreporter: Any) -> None:
    """The hostile-input totals: inputs tried, refusals, exact imports, and the failures."""
    from tests.fuzz import FAILURES, summary_lines

    lines = summary_lines()
    if not lines:
        return
    terminalreporter.section("hostile inputs")
    for line in lines:
        terminalreporter.write_line(line)
    for failure in FAILURES[:20]:
        terminalreporter.write_line(f"FAILED {failure}")


def hdf5_source(src: str | Path, **keys: Any) -> Hdf5SourceConfig:
    """A `kind: hdf5` source section for `src`, validated as params.yaml's and `s2 import hdf5`'s
    are; `keys` are the section's other keys (cameras, lowdim, filter_key, ...)."""
    return parse_section(
        Hdf5SourceConfig, {"kind": "hdf5", "path": str(src), **keys}, "hdf5 import"
    )
