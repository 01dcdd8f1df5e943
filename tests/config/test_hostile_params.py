"""Hostile params.yaml files and command lines: every one is read into Params or refused with one
short ConfigError line, quickly; never another exception, a hang or memory that grows.

Seeded variants of the repository's own params.yaml: bytes flipped, cut short, values replaced
by values of other types (NaN, inf, huge strings, nested lists...), plus the known attacks: an
alias bomb, a recursive alias, duplicate keys, deep nesting, bytes that are not UTF-8.
Also: a DVC stage script writing into a read-only folder says so in one line.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from pipeline.config import Params, load_params
from pipeline.errors import ConfigError
from tests.conftest import REPO
from tests.fuzz import Tally, cut, flip

ODD_VALUES: list[Any] = [
    None,
    True,
    0,
    -1,
    10**30,
    1e308,
    float("nan"),
    float("inf"),
    "",
    "x" * 8000,
    [],
    [[[[]]]],
    {},
    {"kind": "hdf5"},
    ["a"] * 50,
    "🙂",
    "../../etc",
    3.5,
]


def _swapped(data: Any, rng: np.random.Generator) -> Any:
    """A copy of `data` with one value, somewhere, replaced by an odd one."""
    if isinstance(data, dict) and data and rng.random() < 0.8:
        key = list(data)[int(rng.integers(0, len(data)))]
        return {**data, key: _swapped(data[key], rng)}
    if isinstance(data, list) and data and rng.random() < 0.8:
        i = int(rng.integers(0, len(data)))
        return [*data[:i], _swapped(data[i], rng), *data[i + 1 :]]
    return ODD_VALUES[int(rng.integers(0, len(ODD_VALUES)))]


ATTACKS = {
    "alias_bomb": "a: &a [x, x, x, x, x, x, x, x, x, x]\n"
    + "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 10)}]\n"
        for p, c in zip("abcdefgh", "bcdefghi", strict=True)
    )
    + "models: *i\n",
    "recursive_alias": "models: &m\n  dir: *m\n",
    "duplicate_top": "depth: {batch_size: 2}\ndepth: {batch_size: 3}\n",
    "duplicate_nested": "segment:\n  box_threshold: 0.3\n  box_threshold: 0.9\n",
    "deep_list": "sources: " + "[" * 20000 + "]" * 20000 + "\n",
    "deep_map": "sources:\n" + "".join("  " * (i + 1) + f"k{i}:\n" for i in range(200)),
    "merge_key_ok": "base: &b {batch_size: 4}\ndepth:\n  <<: *b\n  normalize: episode\n",
    "huge_string": "segment: {box_threshold: '" + "9" * 8000 + "'}\n",
    "bad_utf8": 'segment: {device: "cpu"}\n# caf\xe9\n',
    "tab_indent": "depth:\n\tbatch_size: 2\n",
    "empty": "",
    "only_comment": "# nothing\n",
    "list_top": "- a\n- b\n",
    "binary": "\x00\x01\x02\x89PNG",
}


@pytest.fixture
def alarm() -> Any:
    """Fail, rather than hang, if one load takes more than a few seconds (pure Python)."""

    def on_alarm(signum: int, frame: Any) -> None:
        raise TimeoutError("load_params took too long")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


@pytest.mark.slow
def test_hostile_params_files(tmp_path: Path, alarm: Any) -> None:
    original = (REPO / "params.yaml").read_bytes()
    base = yaml.safe_load(original)
    rng = np.random.default_rng(41)
    variants: dict[str, bytes] = {
        name: text.encode("latin-1", "replace") if name == "bad_utf8" else text.encode()
        for name, text in ATTACKS.items()
    }
    variants["bad_utf8"] = ATTACKS["bad_utf8"].encode("latin-1")
    for i in range(40):
        variants[f"flip{i}"] = flip(original, rng)
    for i in range(20):
        variants[f"cut{i}"] = cut(original, rng)
    for i in range(60):
        variants[f"swap{i}"] = yaml.safe_dump(_swapped(base, rng), allow_unicode=True).encode()
    tally = Tally("params")
    for name, data in variants.items():
        path = tmp_path / name / "params.yaml"
        path.parent.mkdir()
        path.write_bytes(data)
        start = time.monotonic()
        signal.alarm(5)
        try:
            load_params(path)
            kind = "imported"
        except ConfigError as exc:
            message = str(exc)
            one_line = "\n" not in message and len(message) < 600
            kind = "refused" if one_line else "bad exit"
        except TimeoutError:
            kind = "hang"
        except Exception as exc:  # anything else is what this test exists to find
            kind = "traceback"
            message = f"{type(exc).__name__}: {exc}"
        finally:
            signal.alarm(0)
        assert time.monotonic() - start < 5
        tally.add(name, kind, {"stderr": message if kind != "imported" else ""})
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 100


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("alias_bomb", "its aliases expand to more than 100000 values"),
        ("recursive_alias", "an alias refers to itself"),
        ("duplicate_top", "line 2: duplicate key 'depth' (first at line 1)"),
        ("duplicate_nested", "line 3: duplicate key 'box_threshold' (first at line 2)"),
        ("deep_list", "nested"),
        ("deep_map", "nested deeper than 64"),
        ("huge_string", "segment.box_threshold must be a number, got '99999999"),
        ("bad_utf8", "line 2: byte 0xe9 is not UTF-8 text"),
    ],
)
@pytest.mark.slow
def test_attacks_are_named(tmp_path: Path, name: str, message: str, alarm: Any) -> None:
    path = tmp_path / "params.yaml"
    path.write_bytes(ATTACKS[name].encode("latin-1" if name == "bad_utf8" else "utf-8"))
    signal.alarm(5)
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")) as info:
        load_params(path)
    assert len(str(info.value)) < 300


def test_merge_keys_still_work(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(ATTACKS["merge_key_ok"].replace("base:", "ray:\n  actors: 1\nxbase:"))
    with pytest.raises(ConfigError, match="unknown key xbase"):
        load_params(path)
    path.write_text("depth: &d {batch_size: 4}\nsegment: {batch_size: 2}\n")
    assert load_params(path).depth.batch_size == 4
    assert isinstance(load_params(REPO / "params.yaml"), Params)


def _can_mount_tmpfs() -> bool:
    if not shutil.which("unshare"):
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o ro tmpfs /mnt"], capture_output=True
    )
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="cannot mount a read-only tmpfs (unshare -rm)")
@pytest.mark.slow
def test_stage_into_a_read_only_folder_is_one_line(sample_h5: Path, tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    (repo / "data" / "raw").mkdir(parents=True)
    shutil.copy(REPO / "params.yaml", repo)
    shutil.copy(sample_h5, repo / "data" / "raw" / "scoop_rice.hdf5")
    ro = tmp_path / "ro"
    ro.mkdir()
    stage = [sys.executable, str(REPO / "stages" / "import_source.py"), "scoop_rice"]
    script = (
        f"mount -t tmpfs -o ro tmpfs {ro} && cd {repo} && "
        + " ".join([*stage, "--out", f"{ro}/x.zarr"])
        + "; echo RC $?; "
        + " ".join([*stage, "--out", f"{ro}/sub/x.zarr"])
        + "; echo RC $?"
    )
    run = subprocess.run(
        ["unshare", "-rm", "sh", "-c", script],
        capture_output=True,
        text=True,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO), "S2_CACHE_DIR": str(tmp_path)},
    )
    assert run.stdout.split() == ["RC", "2", "RC", "2"], run
    lines = [line for line in run.stderr.splitlines() if "error" in line]
    assert len(lines) == 2 and "Traceback" not in run.stderr, run.stderr
    assert all("the file system is read-only; write the output elsewhere" in line for line in lines)
    assert lines[0].startswith("import@scoop_rice: error: ")
