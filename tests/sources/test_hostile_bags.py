"""Damaged and odd bags, ROS1, sqlite3 and mcap: each imports exactly what can be read, or is
refused in one line with exit status 2; never a traceback, a hang or a partial output.

Per format, from small bags written with rosbags (uncompressed and compressed: lz4 chunks,
zstd messages, zstd mcap chunks) come more than a hundred variants: cut short, bytes flipped,
header stamps and log times shuffled, a 0x0 image, NaN and inf in states and actions, a
message that does not decompress, an mcap whose summary declares more messages than it
holds, and extreme --fps / --tolerance. An import that succeeds is compared, array for array,
with the import of a clean bag holding exactly the messages rosbags reads from the damaged
one (tests/fuzz_refs.py): damage that goes unnoticed may change values, never drop data.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import struct
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr

from tests.fuzz import Pool, Tally, call_job, cli_job, flip, verdict
from tests.sources.bag_helpers import (
    ACTION,
    IMAGE,
    NS,
    STATE,
    Rec,
    episode,
    image_msg,
    twist_msg,
    write_bag,
)

pytestmark = pytest.mark.slow  # hundreds of damaged bags in three formats

FORMATS = {"ros1": ["none", "lz4"], "sqlite3": ["none", "message"], "mcap": ["none", "storage"]}
IMPORT = ["--fps", "10", "--image-topic", IMAGE, "--state-topic", STATE, "--action-topic", ACTION]


def _small() -> list[Rec]:
    return episode(seconds=1.0, cam_hz=10, joint_hz=40, cmd_hz=20).recs


def _write(dest: Path, fmt: str, compression: str, recs: list[Rec]) -> Path:
    dest.mkdir(parents=True)
    path = dest / ("episode.bag" if fmt == "ros1" else "episode")
    return write_bag(path, fmt, recs, None if compression == "none" else compression)


def _storage(bag: Path) -> Path:
    """The file whose bytes are the bag: the .bag, or the ROS 2 folder's storage file."""
    return bag if bag.is_file() else next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))


def _damaged(base: Path, dest: Path, name: str, mutate: Any) -> Path:
    target = dest / name / base.name
    target.parent.mkdir(parents=True)
    if base.is_dir():
        shutil.copytree(base, target)
    else:
        shutil.copy(base, target)
    f = _storage(target)
    f.write_bytes(mutate(f.read_bytes()))
    return target


def _shuffled(recs: list[Rec], rng: np.random.Generator, what: str) -> list[Rec]:
    """Header stamps (or log times) of one topic permuted among its messages."""
    topic = [IMAGE, STATE, ACTION][int(rng.integers(0, 3))]
    idx = [i for i, r in enumerate(recs) if r.topic == topic]
    perm = rng.permutation(idx)
    out = list(recs)
    for i, j in zip(idx, perm, strict=True):
        if what == "log":
            out[i] = replace(recs[i], log=recs[j].log)
        else:  # header: rebuild the message with the other one's stamp
            out[i] = replace(recs[i], build=_restamped(recs[i], recs[j].log))
    return out


def _restamped(rec: Rec, log: int) -> Any:
    stamp = log - 1_000_000  # 1 ms before the other message's log time

    def build(ts: Any, ros1: bool) -> Any:
        msg = rec.build(ts, ros1)
        t = ts.types["builtin_interfaces/msg/Time"](sec=stamp // NS, nanosec=stamp % NS)
        return replace(msg, header=replace(msg.header, stamp=t))

    return build


def _with(recs: list[Rec], topic: str, index: int, build: Any) -> list[Rec]:
    out, k = [], 0
    for r in recs:
        if r.topic == topic:
            if k == index:
                r = replace(r, build=build)
            k += 1
        out.append(r)
    return out


def _special(recs: list[Rec]) -> dict[str, list[Rec]]:
    log_of = [r.log for r in recs if r.topic == IMAGE]
    cmd_log = [r.log for r in recs if r.topic == ACTION]
    empty = np.zeros((0, 0, 3), np.uint8)
    return {
        "image_0x0": _with(recs, IMAGE, 3, lambda ts, r, t=log_of[3]: image_msg(ts, r, t, empty)),
        "action_nan": _nan_run(recs, cmd_log),
        "action_inf": _with(
            recs, ACTION, 0, lambda ts, r, t=cmd_log[0]: twist_msg(ts, r, t, np.array([np.inf] * 6))
        ),
        "action_beyond_float32": _with(
            recs, ACTION, 2, lambda ts, r, t=cmd_log[2]: twist_msg(ts, r, t, np.full(6, 1e300))
        ),
        "far_future_log": [
            replace(r, log=r.log + 10**18) if i == len(recs) - 1 else r for i, r in enumerate(recs)
        ],
        "image_only_first": [r for r in recs if r.topic != IMAGE or r.log == log_of[0]],
    }


def _nan_run(recs: list[Rec], cmd_log: list[int]) -> list[Rec]:
    """Five commands in a row with NaN: some frame is bound to use one."""
    for k in range(5, 10):
        recs = _with(
            recs, ACTION, k, lambda ts, r, t=cmd_log[k]: twist_msg(ts, r, t, np.full(6, np.nan))
        )
    return recs


def _bad_zstd_message(bag: Path) -> None:
    """sqlite3 with zstd message compression: one message's blob made undecodable."""
    con = sqlite3.connect(_storage(bag))
    row = con.execute("SELECT id, data FROM messages ORDER BY id LIMIT 1 OFFSET 5").fetchone()
    con.execute("UPDATE messages SET data = ? WHERE id = ?", (row[1][:4] + b"garbage" * 3, row[0]))
    con.commit()
    con.close()


def _mcap_records(data: bytes, start: int) -> list[tuple[int, int, int]]:
    """(opcode, offset, length) of the records from `start` up to the footer."""
    out, pos = [], start
    while pos < len(data) - 8:
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        out.append((op, pos, length))
        if op == 0x02:
            break
        pos += 9 + length
    return out


def _mcap_summary(data: bytes) -> list[tuple[int, int, int]]:
    summary = struct.unpack_from("<Q", data, len(data) - 8 - 4 - 8 - 8)[0]
    return _mcap_records(data, summary)


def _mcap_declares_more(data: bytes) -> bytes:
    """Statistics: three more messages declared on every channel than the file holds."""
    out = bytearray(data)
    for op, pos, _ in _mcap_summary(data):
        if op == 0x0B:
            body = pos + 9
            count = struct.unpack_from("<Q", out, body)[0]
            struct.pack_into("<Q", out, body, count + 3)
            n = struct.unpack_from("<I", out, body + 42)[0] // 10
            for k in range(n):
                at = body + 46 + 10 * k + 2
                struct.pack_into("<Q", out, at, struct.unpack_from("<Q", out, at)[0] + 1)
    return bytes(out)


def _mcap_chunk_ends_early(data: bytes) -> bytes:
    """A chunk index whose end time excludes the chunk's last messages: rosbags skips them."""
    out = bytearray(data)
    for op, pos, _ in _mcap_summary(data):
        if op == 0x08:
            start, end = struct.unpack_from("<QQ", out, pos + 9)
            struct.pack_into("<Q", out, pos + 17, start + (end - start) // 2)
    return bytes(out)


def _variants(root: Path, fmt: str, rng: np.random.Generator) -> list[tuple[str, Path, list[str]]]:
    recs = _small()
    out: list[tuple[str, Path, list[str]]] = []
    for compression in FORMATS[fmt]:
        base = _write(root / f"base-{compression}", fmt, compression, recs)
        out.append((f"{compression}/original", base, []))
        data = _storage(base).read_bytes()
        n_cut, n_flip = (12, 36) if compression == "none" else (8, 24)
        for i in range(n_cut):
            at = int(rng.integers(0, len(data)))
            out.append(
                (
                    f"{compression}/cut{i}",
                    _damaged(base, root / "cut", f"{compression}{i}", lambda d, at=at: d[:at]),
                    [],
                )
            )
        for i in range(n_flip):
            seed = int(rng.integers(0, 2**31))
            mutated = _damaged(
                base,
                root / "flip",
                f"{compression}{i}",
                lambda d, s=seed: flip(d, np.random.default_rng(s)),
            )
            out.append((f"{compression}/flip{i}", mutated, []))
    for i in range(6):
        what = "log" if i % 2 else "header"
        bag = _write(root / "shuffled" / str(i), fmt, "none", _shuffled(recs, rng, what))
        out.append((f"shuffled-{what}{i}", bag, []))
    for name, special in _special(recs).items():
        out.append((name, _write(root / "special" / name, fmt, "none", special), []))
    good = _write(root / "good", fmt, "none", recs)
    flags = [
        ["--fps", "1e-300"],
        ["--fps", "1e300"],
        ["--fps", "inf"],
        ["--fps", "nan"],
        ["--fps", "0"],
        ["--fps", "-3"],
        ["--fps", "10000"],
        ["--fps", "0.001"],
        ["--tolerance", "1e300"],
        ["--tolerance", "inf"],
        ["--tolerance", "nan"],
        ["--tolerance", "-1"],
        ["--tolerance", "1e6"],
        ["--tolerance", "0"],
        ["--size", "0x0"],
        ["--size", "100000x100000"],
        ["--size", "1x1"],
        ["--on-nonfinite", "keep"],
        ["--on-lost-messages", "import"],
    ]
    out += [(f"flags: {' '.join(f)}", good, f) for f in flags]
    out.append(
        (
            "action_nan --on-nonfinite keep",
            root / "special" / "action_nan" / good.name,
            ["--on-nonfinite", "keep"],
        )
    )
    if fmt == "sqlite3":
        bag = _write(root / "badzstd", fmt, "message", recs)
        _bad_zstd_message(bag)
        out.append(("message_does_not_decompress", bag, []))
    if fmt == "mcap":
        for name, edit in [
            ("declares_more", _mcap_declares_more),
            ("chunk_ends_early", _mcap_chunk_ends_early),
        ]:
            bag = _damaged(good, root / "summary", name, edit)
            out.append((name, bag, []))
            out.append((f"{name} --on-lost-messages import", bag, ["--on-lost-messages", "import"]))
    return out


def _same_store(a: Path, b: Path) -> str:
    ga, gb = zarr.open_group(a, mode="r"), zarr.open_group(b, mode="r")
    keys = sorted(ga["data"].array_keys())
    if keys != sorted(gb["data"].array_keys()):
        return f"arrays {keys} vs {sorted(gb['data'].array_keys())}"
    for k in [*(f"data/{k}" for k in keys), "meta/episode_ends"]:
        x, y = np.asarray(ga[k][...]), np.asarray(gb[k][...])
        if x.shape != y.shape or not np.array_equal(x, y, equal_nan=True):
            return f"{k} differs"
    ra, rb = ga.attrs["import_report"], gb.attrs["import_report"]
    if (ra["frames"], ra["dropped"]) != (rb["frames"], rb["dropped"]):
        return f"frames/dropped {ra['frames']}/{ra['dropped']} vs {rb['frames']}/{rb['dropped']}"
    return ""


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_damaged_bags(tmp_path: Path, fuzz_pool: Pool, fmt: str) -> None:
    rng = np.random.default_rng(["ros1", "sqlite3", "mcap"].index(fmt) + 20)
    variants = _variants(tmp_path / "in", fmt, rng)
    outs = [tmp_path / "out" / str(i) / "o.zarr" for i in range(len(variants))]
    for o in outs:
        o.parent.mkdir(parents=True)
    jobs = [
        cli_job("import", "bags", bag, o, *IMPORT, *extra)
        for (_, bag, extra), o in zip(variants, outs, strict=True)
    ]
    results = fuzz_pool.map(jobs)
    tally = Tally(f"bags {fmt}")
    done = []
    for (name, bag, extra), out, result in zip(variants, outs, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        if kind == "imported":
            done.append((name, bag, extra, out))
    # The reference: the readable messages as a clean bag, imported with the same options. A
    # bag whose readable messages are the original's must give the original's store (imported
    # once per option set); any other is compared with the import of its own clean rewrite.
    refs = [
        tmp_path / "ref" / str(i) / ("episode.bag" if fmt == "ros1" else "episode")
        for i in range(len(done))
    ]
    for r in refs:
        r.parent.mkdir(parents=True)
    rewrites = fuzz_pool.map(
        [call_job("rewrite_bag", bag, fmt, r) for (_, bag, _, _), r in zip(done, refs, strict=True)]
    )
    originals = {
        (bag, tuple(extra)): out for name, bag, extra, out in done if name.endswith("original")
    }
    digest_of = {
        (bag, tuple(extra)): rw["value"]["sha256"]
        for (name, bag, extra, _), rw in zip(done, rewrites, strict=True)
        if name.endswith("original") and not rw.get("traceback")
    }
    original_digests = {d: originals[k] for k, d in digest_of.items()}
    todo = []
    for item, rewrite, ref in zip(done, rewrites, refs, strict=True):
        name, _, extra, out = item
        if rewrite.get("traceback"):
            tally.not_exact(
                name, f"its readable messages cannot be rewritten: {rewrite['traceback'][-300:]}"
            )
            continue
        same = original_digests.get(rewrite["value"]["sha256"]) if not extra else None
        if same is not None:
            if why := _same_store(out, same):
                tally.not_exact(name, f"{why} (its messages are the original's)")
            continue
        todo.append((name, extra, out, ref))
    ref_outs = [ref.parent / "ref.zarr" for *_, ref in todo]
    ref_runs = fuzz_pool.map(
        [
            cli_job("import", "bags", ref, o, *IMPORT, *extra)
            for (_, extra, _, ref), o in zip(todo, ref_outs, strict=True)
        ]
    )
    for (name, _, out, _), run, ref_out in zip(todo, ref_runs, ref_outs, strict=True):
        if run.get("rc") != 0:
            tally.not_exact(
                name, f"a clean bag of its messages is refused: {run.get('stderr', '')[-300:]}"
            )
        elif why := _same_store(out, ref_out):
            tally.not_exact(name, why)
    _check_reports(tally, variants, outs, results)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 100


def _check_reports(tally: Tally, variants: list[Any], outs: list[Path], results: list[Any]) -> None:
    """What the explicit options promise: kept non-finite values and lost messages counted."""
    for (name, _, _), out, result in zip(variants, outs, results, strict=True):
        if result.get("rc") != 0:
            continue
        report = json.loads((out / "zarr.json").read_text())["attributes"]["import_report"]
        episode = report["episodes"][0]
        if name == "action_nan --on-nonfinite keep" and not episode["nonfinite"].get("action"):
            tally.failures.append(f"{tally.family}/{name}: kept NaN not counted: {episode}")
        lossy = name.startswith(("declares_more", "chunk_ends_early"))
        if lossy and name.endswith("--on-lost-messages import") and not episode["lost"]:
            tally.failures.append(f"{tally.family}/{name}: lost messages not counted: {episode}")


def test_bags_info_compares_declared_counts(tmp_path: Path, run_cli) -> None:
    good = _write(tmp_path / "good", "mcap", "none", _small())
    bad = _damaged(good, tmp_path, "bad", _mcap_declares_more)
    rc, out, err = run_cli("bags", "info", bad)
    assert rc == 2 and "the index declares messages that cannot be read" in err
    assert "/cam/image: the index declares 11 messages, 1 of them cannot be read" in out
    rc, out, _ = run_cli("bags", "info", good, "--json")
    info = json.loads(out[out.index("[") :])
    assert rc == 0 and info[0]["lost"] == {}
    assert {t["topic"]: t["declared"] for t in info[0]["topics"]}[IMAGE] == 10
