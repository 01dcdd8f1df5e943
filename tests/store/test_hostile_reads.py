"""Damaged stores read by the commands that read them, and store attributes of the wrong type.

Shards: from one imported store (one camera, the simulator's depth and segmentation maps) come
variants with one shard file damaged: bytes flipped in its index (always caught by zarr's
CRC-32C of the index), in its chunks (caught by the codec, or by the commit's checksum
record with `--verify`), or cut short, with and without the commit's record of its files (a
store written before the record). Each runs as `s2 depth` / `s2 segment` (models, tiny ones,
and the simulator's ground truth) and as `s2 inspect --verify`: one line naming the store, the
array and the file, exit status 2, nothing written, no traceback, not a line of asyncio noise;
or, where the damage decodes (a flipped byte in a lossless chunk without a record), exactly
what zarr itself reads.

Attributes: every attribute of `schema.ATTR_TYPES` set to a value of another type (generated
from the table: `schema_version: true`, `"1"`; `chunk_rows: "16"`; ...), and `cameras` /
`lowdim` / `maps` naming arrays that are not there, on an imported and a depth store: refused
at open, naming the attribute.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline import schema
from pipeline.config import DepthConfig, ModelsConfig, RayConfig
from pipeline.config.stages import DepthStage
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages import ground_truth
from tests.conftest import hdf5_source
from tests.fuzz import Pool, Tally, call_job, cli_job, flip, verdict

CAMERA = "robot0_eye_in_hand_image"
PROMPT = "rice. bowl."


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("reads")
    src = write_sample_hdf5(
        root / "s.hdf5", demos=2, seed=5, frames=8, cameras=("robot0_eye_in_hand",), size=24
    )
    imported = root / "imported.zarr"
    import_hdf5(hdf5_source(src), imported)
    depth = root / "depth.zarr"
    cfg = DepthStage(DepthConfig(method="ground_truth"), ModelsConfig(), RayConfig(enabled=False))
    ground_truth.build_depth(cfg, imported, depth)
    return {"imported": imported, "depth": depth}


def error_line(result: dict[str, Any]) -> str:
    """The `s2: error:` line of a run (a progress bar may share its line)."""
    err = result.get("stderr") or ""
    return err[err.rindex("s2: error:") :].splitlines()[0] if "s2: error:" in err else ""


def _legacy(store: Path) -> None:
    """The store as written before stores recorded their files."""
    meta = json.loads((store / "zarr.json").read_text())
    meta["attributes"].pop(schema.ATTR_FILES)
    (store / "zarr.json").write_text(json.dumps(meta))


def _index_bytes(store: Path, rel: str) -> int:
    """The size of a shard file's index (and its CRC) at its end: 16 bytes a chunk, + 4."""
    arr_dir = store / rel.split("/c/")[0]
    meta = json.loads((arr_dir / "zarr.json").read_text())
    if meta["codecs"][0]["name"] != "sharding_indexed":
        return 0
    shard = meta["chunk_grid"]["configuration"]["chunk_shape"]
    inner = meta["codecs"][0]["configuration"]["chunk_shape"]
    n = int(np.prod([s // i for s, i in zip(shard, inner, strict=True)]))
    return 16 * n + 4


# The commands, and the data/ array each reads beside meta/ (which every one reads).
COMMANDS: list[tuple[str, list[str]]] = [
    ("robot0_eye_in_hand_image", ["depth", "--local", "--models-dir", "{tiny}"]),
    (
        "robot0_eye_in_hand_image",
        ["segment", "--prompt", PROMPT, "--local", "--models-dir", "{tiny}"],
    ),
    ("robot0_eye_in_hand_depth", ["depth", "--local", "--method", "ground_truth"]),
    (
        "robot0_eye_in_hand_segmentation_class",
        ["segment", "--prompt", PROMPT, "--local", "--method", "ground_truth"],
    ),
]


def _argv(i: int, tiny: Path, store: Path, out: Path) -> list[str]:
    name, *opts = (str(o).format(tiny=tiny) for o in COMMANDS[i][1])
    return [name, str(store), str(out), *opts]


def _reads(i: int, rel: str) -> bool:
    return rel.startswith("meta/") or rel.startswith(f"data/{COMMANDS[i][0]}/")


def _arrays(store: Path) -> dict[str, np.ndarray]:
    import zarr

    group = zarr.open_group(store, mode="r")
    return {
        name: np.asarray(node[...])
        for name, node in group.members(max_depth=None)
        if isinstance(node, zarr.Array)
    }


def _damage(path: Path, kind: str, tail: int, rng: np.random.Generator) -> None:
    """`index`: a byte of a shard's index or its CRC-32C (zarr always notices); `cut`: the
    file cut short (its index with it); `data`: bytes of the chunks flipped (the codec may
    notice; a store's record always does, with --verify)."""
    data = path.read_bytes()
    if kind == "index":
        out = bytearray(data)
        out[len(data) - int(rng.integers(1, tail + 1))] ^= int(rng.integers(1, 256))
        path.write_bytes(bytes(out))
    elif kind == "cut":
        path.write_bytes(data[: int(rng.integers(0, len(data)))])
    else:
        body = data[: max(1, len(data) - tail)]
        path.write_bytes(flip(body, rng) + data[len(body) :])


@pytest.mark.slow
def test_damaged_shards_read_by_commands(
    stores: dict[str, Path], tiny: Path, tmp_path: Path, fuzz_pool: Pool
) -> None:
    base = stores["imported"]
    files = sorted(
        p.relative_to(base).as_posix()
        for p in base.rglob("*")
        if p.is_file() and p.name != "zarr.json"
    )
    sharded = [f for f in files if _index_bytes(base, f)]
    rng = np.random.default_rng(211)
    refs = {}
    for i in range(len(COMMANDS)):  # what each command writes from the undamaged store
        refs[i] = tmp_path / "ref" / f"{i}.zarr"
        refs[i].parent.mkdir(exist_ok=True)
    ref_results = fuzz_pool.map([cli_job(*_argv(i, tiny, base, refs[i])) for i in refs])
    assert all(r.get("rc") == 0 for r in ref_results), ref_results
    # name, store, damaged file, kind, recorded (the commit's file record kept)
    variants: list[tuple[str, Path, str, str, bool]] = []
    for i in range(32):
        kind = ["index", "cut", "data", "index", "cut", "data", "cut", "index"][i % 8]
        pool = sharded if kind == "index" else files
        rel = pool[int(rng.integers(0, len(pool)))]
        recorded = i % 3 != 2  # a third written "before the record": no `files` attribute
        copy = tmp_path / "v" / f"{i:02d}" / "s.zarr"
        shutil.copytree(base, copy)
        _damage(copy / rel, kind, _index_bytes(copy, rel), rng)
        if not recorded:
            _legacy(copy)
        label = f"{i:02d}-{kind}-{'recorded' if recorded else 'legacy'}-{rel.replace('/', '.')}"
        variants.append((label, copy, rel, kind, recorded))
    jobs, runs = [], []  # runs: (variant, command index or None for --verify, output)
    for v, (_, store, _, kind, _) in enumerate(variants):
        jobs.append(cli_job("inspect", store, "--verify"))
        runs.append((v, None, None))
        if kind != "data":  # damage zarr always notices: every command that reads it refuses
            c = v % len(COMMANDS)
            out = store.parent / "out.zarr"
            jobs.append(cli_job(*_argv(c, tiny, store, out)))
            runs.append((v, c, out))
    results = fuzz_pool.map(jobs)
    tally = Tally("damaged reads")
    consistent: list[tuple[str, Path]] = []
    for (v, c, out), result in zip(runs, results, strict=True):
        name, store, rel, kind, recorded = variants[v]
        job = f"{name}/" + ("inspect --verify" if c is None else " ".join(COMMANDS[c][1][:3]))
        got = verdict(result, out)
        tally.add(job, got, result)
        if c is None:  # --verify: every checksum of the record, every chunk through zarr
            must_refuse = recorded or kind != "data"
        else:  # a store's record refuses a cut file at open; zarr notices the rest on reading
            must_refuse = (recorded and kind == "cut") or _reads(c, rel)
        if got == "refused":
            line = error_line(result)
            if str(store) not in line or rel not in line:
                tally.failures.append(f"{job}: the error does not name the store and {rel}: {line}")
            if "asyncio" in result["stderr"] or "Task was" in result["stderr"]:
                tally.failures.append(f"{job}: asyncio noise: {result['stderr'][-300:]}")
        elif got == "imported":
            if must_refuse:
                tally.not_exact(job, f"exit 0 with {rel} damaged")
            elif c is None:
                consistent.append((job, store))  # what it read is what zarr reads
            elif out is not None:
                want, have = _arrays(refs[c]), _arrays(out)
                if sorted(want) != sorted(have) or any(
                    not np.array_equal(want[k], have[k]) for k in want
                ):
                    tally.not_exact(job, f"the output differs from the undamaged store's ({rel})")
    checks = fuzz_pool.map([call_job("store_consistent", s) for _, s in consistent])
    for (job, _), check in zip(consistent, checks, strict=True):
        if check.get("traceback") or not check["value"]["equal"]:
            tally.not_exact(job, (check.get("traceback") or check["value"]["why"])[-300:])
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 50 and tally.counts["clean refusals"] >= 30


# ---------------------------------------------------------------------------------------------
# Attributes of the wrong type

WRONG: list[Any] = [True, False, "1", "text", 1.5, 0, -3, [], [1, 2], ["a"], {}, {"a": 1}, None]


def _wrong_for(t: schema.AttrType, rng: np.random.Generator) -> Any:
    """A value `t` refuses, drawn from WRONG."""
    bad = [v for v in WRONG if not t.ok(v)]
    return bad[int(rng.integers(0, len(bad)))]


def _edit(store: Path, change: Callable[[dict[str, Any]], None]) -> None:
    meta = json.loads((store / "zarr.json").read_text())
    change(meta["attributes"])
    (store / "zarr.json").write_text(json.dumps(meta))


def _set(path: list[str | int], value: Any) -> Callable[[dict[str, Any]], None]:
    def change(attrs: dict[str, Any]) -> None:
        node: Any = attrs
        for key in path[:-1]:
            node = node.setdefault(key, {}) if isinstance(node, dict) else node[key]
        node[path[-1]] = value

    return change


def _attribute_variants(
    kind: str, store: Path, rng: np.random.Generator
) -> list[tuple[str, Callable[[dict[str, Any]], None], str]]:
    """(name, edit, the attribute the error must name), generated from schema.ATTR_TYPES."""
    attrs = json.loads((store / "zarr.json").read_text())["attributes"]
    out = []
    for name, t in schema.ATTR_TYPES.items():
        value = _wrong_for(t, rng)
        out.append((f"{kind}-{name}={json.dumps(value)}", _set([name], value), name))
        present = attrs.get(name)
        for field, ft in t.fields:  # a field of a mapping the store has
            if isinstance(present, dict) and field in present:
                v = _wrong_for(ft, rng)
                out.append((f"{kind}-{name}.{field}={json.dumps(v)}", _set([name, field], v), name))
        if t.each is not None and isinstance(present, dict) and present:
            key = sorted(present)[0]
            for field, ft in t.each.fields:
                if isinstance(present[key], dict) and field in present[key]:
                    v = _wrong_for(ft, rng)
                    label = f"{kind}-{name}[{key}].{field}={json.dumps(v)}"
                    out.append((label, _set([name, key, field], v), name))
            if not t.each.fields:  # a mapping of plain values (frames_without_detection)
                v = _wrong_for(t.each, rng)
                out.append((f"{kind}-{name}[{key}]={json.dumps(v)}", _set([name, key], v), name))
    for name in (schema.ATTR_CAMERAS, schema.ATTR_LOWDIM, schema.ATTR_MAPS):
        if isinstance(attrs.get(name), list) and (kind == "imported" or name != schema.ATTR_MAPS):
            ghost = f"nope{int(rng.integers(0, 99))}_image"
            out.append((f"{kind}-{name}+ghost", _set([name], [*attrs[name], ghost]), name))
    if kind == "imported":  # a camera list naming an array that is no camera's frames
        vector = attrs[schema.ATTR_LOWDIM][0]
        out.append((f"{kind}-cameras-names-a-vector", _set(["cameras"], [vector]), "cameras"))
    first = sorted(attrs[schema.ATTR_FILES])[0]
    out.append((f"{kind}-files-bool-size", _set([schema.ATTR_FILES, first], [True, "0"]), "files"))
    return out


@pytest.mark.slow
def test_store_attributes_of_the_wrong_type(
    stores: dict[str, Path], tmp_path: Path, fuzz_pool: Pool
) -> None:
    rng = np.random.default_rng(17)
    variants: list[tuple[str, Path, str]] = []
    jobs = []
    for kind, base in stores.items():
        for name, change, attr in _attribute_variants(kind, base, rng):
            copy = tmp_path / "v" / f"{len(variants):03d}" / "s.zarr"
            shutil.copytree(base, copy)
            _edit(copy, change)
            variants.append((name, copy, attr))
            jobs.append(cli_job("inspect", copy))
            if kind == "imported":  # a stage reading it: refused at open too
                out = copy.parent / "out.zarr"
                jobs.append(cli_job("depth", copy, out, "--local", "--method", "ground_truth"))
    results = fuzz_pool.map(jobs)
    tally = Tally("store attributes")
    k = 0
    for name, copy, attr in variants:
        runs = 2 if name.startswith("imported") else 1
        for result in results[k : k + runs]:
            out = copy.parent / "out.zarr"
            kind = verdict(result, out)
            tally.add(name, kind, result)
            line = error_line(result)
            if kind == "refused" and f"'{attr}'" not in line:
                tally.failures.append(f"{name}: the error does not name {attr!r}: {line}")
            if kind == "imported":
                tally.not_exact(name, "a store with a wrong attribute was read")
        k += runs
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 40
