"""Damaged and odd HDF5 files: each imports exactly what plain h5py reads, or is refused in one
line with exit status 2; never a traceback, a hang or a partial output.

From two robomimic-layout files (one plain, one gzip-compressed; two cameras, vectors, a depth
map, integer segmentation ids, filter keys, instructions) come more than a hundred variants:
cut short, bytes flipped, and structural edits made with h5py (groups and datasets swapped,
dangling and external links, compound / scalar / string datasets, dtypes changed, non-UTF-8
attributes, NaN and inf, lengths that disagree). Every variant runs as `s2 import hdf5` in a
fuzz worker (tests/fuzz.py); the totals are printed at the end of the run.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
from collections.abc import Callable, Sequence
from pathlib import Path

import h5py
import numpy as np
import pytest
import zarr

from tests.fuzz import Pool, Tally, call_job, cli_job, damaged_copies, verdict

Edit = Callable[[h5py.File], None]


def _base(path: Path, *, compression: str | None) -> Path:
    rng = np.random.default_rng(7)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Test", "type": 1})
        for i, n in enumerate([5, 4, 6], start=1):
            g = data.create_group(f"demo_{i}")
            g.attrs["ep_meta"] = json.dumps({"lang": f"scoop {i}"})
            obs = g.create_group("obs")
            opts = {"compression": compression} if compression else {}
            for cam in ("agentview_image", "eye_in_hand_rgb"):
                obs.create_dataset(cam, data=rng.integers(0, 256, (n, 6, 6, 3), np.uint8), **opts)
            obs.create_dataset("eef_pos", data=rng.normal(size=(n, 3)))
            obs.create_dataset("object", data=rng.normal(size=(n, 5)).astype(np.float32), **opts)
            obs.create_dataset("agentview_depth", data=rng.random((n, 6, 6, 1), np.float32))
            seg = rng.integers(0, 9, (n, 6, 6, 1)).astype(np.int32)
            obs.create_dataset("agentview_segmentation_instance", data=seg, **opts)
            g.create_dataset("actions", data=rng.normal(size=(n, 7)))
        f.create_dataset("mask/train", data=np.array([b"demo_1", b"demo_2"]))
        f.create_dataset("mask/valid", data=np.array([b"demo_3"]))
    return path


def _swap(f: h5py.File, where: str, make: Callable[[h5py.Group, str], None]) -> None:
    parent, _, name = where.rpartition("/")
    del f[where]
    make(f[parent] if parent else f, name)


def _set_attr_bytes(f: h5py.File, where: str, name: str, raw: bytes) -> None:
    f[where].attrs.create(name, data=raw, dtype=h5py.string_dtype("utf-8", None))


EDITS: dict[str, Edit] = {
    "data_is_dataset": lambda f: _swap(f, "data", lambda g, n: g.create_dataset(n, data=[1])),
    "demo_is_dataset": lambda f: _swap(f, "data/demo_2", lambda g, n: g.create_dataset(n, data=1)),
    "obs_is_dataset": lambda f: _swap(
        f, "data/demo_1/obs", lambda g, n: g.create_dataset(n, data=[1])
    ),
    "obs_key_is_group": lambda f: _swap(
        f, "data/demo_2/obs/eef_pos", lambda g, n: g.create_group(n)
    ),
    "camera_is_group": lambda f: _swap(
        f, "data/demo_1/obs/agentview_image", lambda g, n: g.create_group(n)
    ),
    "actions_is_group": lambda f: _swap(f, "data/demo_3/actions", lambda g, n: g.create_group(n)),
    "mask_is_dataset": lambda f: _swap(f, "mask", lambda g, n: g.create_dataset(n, data=[1])),
    "mask_key_is_group": lambda f: _swap(f, "mask/train", lambda g, n: g.create_group(n)),
    "dangling_obs": lambda f: _swap(
        f, "data/demo_2/obs/object", lambda g, n: g.__setitem__(n, h5py.SoftLink("/nowhere"))
    ),
    "dangling_actions": lambda f: _swap(
        f, "data/demo_1/actions", lambda g, n: g.__setitem__(n, h5py.SoftLink("/data/x"))
    ),
    "dangling_demo": lambda f: _swap(
        f, "data/demo_3", lambda g, n: g.__setitem__(n, h5py.SoftLink("/gone"))
    ),
    "external_missing": lambda f: _swap(
        f,
        "data/demo_1/obs/eef_pos",
        lambda g, n: g.__setitem__(n, h5py.ExternalLink("missing.hdf5", "/x")),
    ),
    "soft_link_ok": lambda f: _swap(
        f,
        "data/demo_3/obs/object",
        lambda g, n: g.__setitem__(n, h5py.SoftLink("/data/demo_3/obs/eef_pos")),
    ),
    "compound_obs": lambda f: _swap(
        f,
        "data/demo_1/obs/object",
        lambda g, n: g.create_dataset(n, data=np.zeros(5, [("a", "f4"), ("b", "i4")])),
    ),
    "compound_actions": lambda f: _swap(
        f,
        "data/demo_2/actions",
        lambda g, n: g.create_dataset(n, data=np.zeros(4, [("a", "f8")] * 1)),
    ),
    "scalar_obs": lambda f: _swap(
        f, "data/demo_1/obs/eef_pos", lambda g, n: g.create_dataset(n, data=1.5)
    ),
    "scalar_actions": lambda f: _swap(
        f, "data/demo_1/actions", lambda g, n: g.create_dataset(n, data=2.0)
    ),
    "string_obs": lambda f: _swap(
        f, "data/demo_2/obs/eef_pos", lambda g, n: g.create_dataset(n, data=np.array([b"x"] * 4))
    ),
    "vlen_string_actions": lambda f: _swap(
        f,
        "data/demo_1/actions",
        lambda g, n: g.create_dataset(n, data=["a"] * 5, dtype=h5py.string_dtype()),
    ),
    "complex_obs": lambda f: _swap(
        f,
        "data/demo_1/obs/eef_pos",
        lambda g, n: g.create_dataset(n, data=np.zeros((5, 3), np.complex64)),
    ),
    "actions_1d": lambda f: _swap(
        f, "data/demo_1/actions", lambda g, n: g.create_dataset(n, data=np.zeros(5))
    ),
    "actions_3d": lambda f: _swap(
        f, "data/demo_1/actions", lambda g, n: g.create_dataset(n, data=np.zeros((5, 7, 1)))
    ),
    "obs_float16": lambda f: _swap(
        f,
        "data/demo_2/obs/object",
        lambda g, n: g.create_dataset(n, data=np.ones((4, 5), np.float16)),
    ),
    "obs_all_float16": lambda f: [
        _swap(
            f,
            f"data/demo_{i}/obs/object",
            lambda g, n, k=k: g.create_dataset(n, data=np.ones((k, 5), np.float16)),
        )
        for i, k in ((1, 5), (2, 4), (3, 6))
    ],
    "obs_big_endian": lambda f: [
        _swap(
            f,
            f"data/demo_{i}/obs/eef_pos",
            lambda g, n, k=k: g.create_dataset(n, data=np.arange(3 * k, dtype=">f8").reshape(k, 3)),
        )
        for i, k in ((1, 5), (2, 4), (3, 6))
    ],
    "seg_uint16_everywhere": lambda f: [
        _swap(
            f,
            f"data/demo_{i}/obs/agentview_segmentation_instance",
            lambda g, n, k=k: g.create_dataset(n, data=np.full((k, 6, 6, 1), 65535, np.uint16)),
        )
        for i, k in ((1, 5), (2, 4), (3, 6))
    ],
    "bool_obs": lambda f: [
        _swap(
            f,
            f"data/demo_{i}/obs/object",
            lambda g, n, k=k: g.create_dataset(n, data=np.ones((k, 5), bool)),
        )
        for i, k in ((1, 5), (2, 4), (3, 6))
    ],
    "camera_float": lambda f: _swap(
        f,
        "data/demo_2/obs/agentview_image",
        lambda g, n: g.create_dataset(n, data=np.zeros((4, 6, 6, 3), np.float32)),
    ),
    "camera_4_channels": lambda f: _swap(
        f,
        "data/demo_1/obs/agentview_image",
        lambda g, n: g.create_dataset(n, data=np.zeros((5, 6, 6, 4), np.uint8)),
    ),
    "camera_wrong_size": lambda f: _swap(
        f,
        "data/demo_3/obs/agentview_image",
        lambda g, n: g.create_dataset(n, data=np.zeros((6, 7, 6, 3), np.uint8)),
    ),
    "obs_too_short": lambda f: _swap(
        f,
        "data/demo_2/obs/object",
        lambda g, n: g.create_dataset(n, data=np.zeros((3, 5), np.float32)),
    ),
    "actions_too_long": lambda f: _swap(
        f, "data/demo_2/actions", lambda g, n: g.create_dataset(n, data=np.zeros((9, 7)))
    ),
    "actions_wider": lambda f: _swap(
        f, "data/demo_3/actions", lambda g, n: g.create_dataset(n, data=np.zeros((6, 8)))
    ),
    "zero_steps": lambda f: [
        _swap(f, f"data/demo_2/{k}", lambda g, n, s=s: g.create_dataset(n, data=np.zeros(s)))
        for k, s in [("actions", (0, 7))]
    ],
    "nan_action": lambda f: f["data/demo_2/actions"].__setitem__((1, 3), np.nan),
    "inf_lowdim": lambda f: f["data/demo_1/obs/eef_pos"].__setitem__((2, 0), np.inf),
    "nan_map": lambda f: f["data/demo_3/obs/agentview_depth"].__setitem__((0, 1, 1, 0), np.nan),
    "beyond_float32": lambda f: f["data/demo_1/actions"].__setitem__((0, 0), 1e300),
    "obs_key_missing": lambda f: f.__delitem__("data/demo_3/obs/object"),
    "actions_missing": lambda f: f.__delitem__("data/demo_1/actions"),
    "obs_missing": lambda f: f.__delitem__("data/demo_2/obs"),
    "no_demos": lambda f: [f["data"].__delitem__(k) for k in list(f["data"])],
    "non_utf8_ep_meta": lambda f: _set_attr_bytes(
        f, "data/demo_2", "ep_meta", b'{"lang": "\xff\xfe"}'
    ),
    "non_utf8_env_args": lambda f: _set_attr_bytes(f, "data", "env_args", b"\xc3\x28"),
    "non_utf8_problem_info": lambda f: _set_attr_bytes(f, "data", "problem_info", b"\xff"),
    "bytes_ep_meta": lambda f: f["data/demo_1"].attrs.__setitem__(
        "ep_meta", np.bytes_(b'{"lang": "ok"}')
    ),
    "bad_json_ep_meta": lambda f: f["data/demo_1"].attrs.__setitem__("ep_meta", "{not json"),
    "deep_json_ep_meta": lambda f: f["data/demo_1"].attrs.__setitem__(
        "ep_meta", "[" * 5000 + "]" * 5000
    ),
    "int_ep_meta": lambda f: f["data/demo_1"].attrs.__setitem__("ep_meta", 7),
    "libero_problem_info": lambda f: (
        [
            f["data"].attrs.__setitem__(
                "problem_info", json.dumps({"language_instruction": "open the drawer"})
            )
        ]
        + [f[f"data/demo_{i}"].attrs.__delitem__("ep_meta") for i in (1, 2, 3)]
    ),
    "non_utf8_mask_name": lambda f: _swap(
        f, "mask/train", lambda g, n: g.create_dataset(n, data=np.array([b"demo_1", b"\xffdemo"]))
    ),
    "mask_unknown_name": lambda f: _swap(
        f, "mask/valid", lambda g, n: g.create_dataset(n, data=np.array([b"demo_3", b"demo_9"]))
    ),
    "mask_numbers": lambda f: _swap(
        f, "mask/valid", lambda g, n: g.create_dataset(n, data=np.array([1, 2]))
    ),
    "mask_2d": lambda f: _swap(
        f, "mask/valid", lambda g, n: g.create_dataset(n, data=np.array([[b"demo_1"]]))
    ),
    "demo_gap_numbering": lambda f: f.move("data/demo_2", "data/demo_10"),
    "stray_group": lambda f: f["data"].create_group("not_a_demo"),
    "obs_action_key": lambda f: [
        f[f"data/demo_{i}/obs"].create_dataset("action", data=np.zeros((k, 2)))
        for i, k in ((1, 5), (2, 4), (3, 6))
    ],
}


def _edited(base: Path, dest: Path, name: str, edit: Edit) -> Path:
    path = dest / name / base.name
    path.parent.mkdir(parents=True)
    shutil.copy(base, path)
    with h5py.File(path, "r+") as f:
        edit(f)
    return path


@pytest.mark.parametrize("compression", [None, "gzip"])
@pytest.mark.slow
def test_damaged_hdf5_files(tmp_path: Path, fuzz_pool: Pool, compression: str | None) -> None:
    base = _base(tmp_path / "base.hdf5", compression=compression)
    rng = np.random.default_rng(11 if compression else 12)
    variants = [("original", base)]
    variants += list(damaged_copies(base, tmp_path / "damaged", rng, cuts=12, flips=24))
    if compression is None:
        variants += [(n, _edited(base, tmp_path / "edited", n, e)) for n, e in EDITS.items()]
    outs = [path.parent / "out.zarr" for _, path in variants]
    results = fuzz_pool.map(
        [cli_job("import", "hdf5", p, o) for (_, p), o in zip(variants, outs, strict=True)]
    )
    tally = Tally("hdf5")
    imported = []
    for (name, path), out, result in zip(variants, outs, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        if kind == "imported":
            imported.append((name, path, out))
    checks = fuzz_pool.map([call_job("hdf5_expected", p, o) for _, p, o in imported])
    for (name, _, _), check in zip(imported, checks, strict=True):
        if check.get("traceback") or not check["value"]["equal"]:
            tally.not_exact(name, (check.get("traceback") or check["value"]["why"])[-300:])
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["exact imports"] >= 3 and tally.counts["clean refusals"] >= 10


# ---------------------------------------------------------------------------------------------
# Arrays named as cameras (`*_image`, `*_rgb`) whose data is not RGB uint8 (T, H, W, 3)

NOT_RGB: dict[str, Callable[[np.random.Generator, int], np.ndarray]] = {
    "rgba": lambda rng, n: rng.integers(0, 256, (n, 6, 6, 4), np.uint8),
    "gray_hw1": lambda rng, n: rng.integers(0, 256, (n, 6, 6, 1), np.uint8),
    "gray_hw": lambda rng, n: rng.integers(0, 256, (n, 6, 6), np.uint8),
    "two_channels": lambda rng, n: rng.integers(0, 256, (n, 6, 6, 2), np.uint8),
    "five_channels": lambda rng, n: rng.integers(0, 256, (n, 6, 6, 5), np.uint8),
    "channels_first": lambda rng, n: rng.integers(0, 256, (n, 3, 6, 7), np.uint8),
    "float32_rgb": lambda rng, n: rng.random((n, 6, 6, 3), np.float32),
    "float64_rgba": lambda rng, n: rng.random((n, 6, 6, 4)),
    "uint16_rgb": lambda rng, n: rng.integers(0, 65536, (n, 6, 6, 3), np.uint16),
    "int8_rgb": lambda rng, n: rng.integers(-128, 128, (n, 6, 6, 3), np.int8),
    "bool_rgb": lambda rng, n: rng.random((n, 6, 6, 3)) > 0.5,
    "rgb_5d": lambda rng, n: rng.integers(0, 256, (n, 6, 6, 3, 1), np.uint8),
    "flat_pixels": lambda rng, n: rng.integers(0, 256, (n, 108), np.uint8),
}
LENGTHS = {"demo_1": 5, "demo_2": 4, "demo_3": 6}  # as _base writes them


def _add_obs(key: str, make: Callable[[np.random.Generator, int], np.ndarray]) -> Edit:
    def edit(f: h5py.File) -> None:
        rng = np.random.default_rng(len(key))
        for demo, n in LENGTHS.items():
            f[f"data/{demo}/obs"].create_dataset(key, data=make(rng, n))

    return edit


def test_camera_named_arrays_that_are_not_rgb(tmp_path: Path, fuzz_pool: Pool) -> None:
    """Refused when an import would take them by default (as maps, silently), whatever else
    is chosen; imported as they are when --lowdim names them."""
    base = _base(tmp_path / "base.hdf5", compression=None)
    variants: list[tuple[str, Path, str, list[str]]] = []
    for suffix in ("_image", "_rgb"):
        key = f"frontview{suffix}"
        for kind, make in NOT_RGB.items():
            path = _edited(base, tmp_path / "edited", f"{kind}{suffix}", _add_obs(key, make))
            variants.append((f"{kind}{suffix}", path, key, []))
            if kind in ("rgba", "float32_rgb"):
                variants.append(
                    (f"{kind}{suffix} --camera", path, key, ["--camera", "agentview_image"])
                )
                variants.append((f"{kind}{suffix} --lowdim", path, key, ["--lowdim", key]))
    outs = [tmp_path / "out" / str(i) / "o.zarr" for i in range(len(variants))]
    for o in outs:
        o.parent.mkdir(parents=True)
    results = fuzz_pool.map(
        [
            cli_job("import", "hdf5", p, o, *extra)
            for (_, p, _, extra), o in zip(variants, outs, strict=True)
        ]
    )
    tally = Tally("hdf5 not rgb")
    for (name, path, key, extra), out, result in zip(variants, outs, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        wanted = "imported" if "--lowdim" in extra else "refused"
        if kind != wanted:
            tally.failures.append(f"{tally.family}/{name}: {kind}, expected {wanted}")
        elif (
            kind == "refused"
            and f"obs/{key} in demo_1 is named as a camera but is" not in result["stderr"]
        ):
            tally.failures.append(
                f"{tally.family}/{name}: refused, but not by name: {result['stderr'][-300:]}"
            )
        elif kind == "imported":
            with h5py.File(path, "r") as f:
                want = np.concatenate([f[f"data/{d}/obs/{key}"][()] for d in LENGTHS])
            got = np.asarray(zarr.open_group(out, mode="r")[f"data/{key}"][...])
            stored = np.float32 if want.dtype.kind == "f" else want.dtype
            if got.dtype != stored or not np.array_equal(got, want.astype(stored)):
                tally.not_exact(name, f"data/{key} is {got.dtype} {got.shape}, not the source's")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["inputs tried"] >= 20 and tally.counts["clean refusals"] >= 20


# ---------------------------------------------------------------------------------------------
# Sources that are not regular files: opening a FIFO blocks, a device never ends

DEVICES = ["/dev/zero", "/dev/null", "/dev/urandom", "/dev/full"]


def special_files(root: Path, names: Sequence[str]) -> list[tuple[str, Path]]:
    """A FIFO per name, a socket and the character devices, each also given through a
    symbolic link and through a link to that link."""
    root.mkdir(parents=True, exist_ok=True)
    targets: list[tuple[str, Path]] = []
    for name in names:
        os.mkfifo(root / name)
        targets.append((f"fifo {name}", root / name))
    sock = root / f"sock{Path(names[0]).suffix}"
    if len(str(sock)) < 100:  # the limit of a unix socket's path
        with socket.socket(socket.AF_UNIX) as s:
            s.bind(str(sock))
        targets.append(("socket", sock))
    targets += [(dev, Path(dev)) for dev in DEVICES if Path(dev).exists()]
    out = []
    for label, target in targets:
        out.append((label, target))
        link = root / f"link{len(out)}{Path(names[0]).suffix}"
        link.symlink_to(target)
        out.append((f"{label} via a link", link))
        chain = root / f"chain{len(out)}{Path(names[0]).suffix}"
        chain.symlink_to(link)
        out.append((f"{label} via a link to a link", chain))
    return out


def test_special_files_as_hdf5_sources(tmp_path: Path, fuzz_pool: Pool) -> None:
    variants = special_files(tmp_path / "in", ["pipe.hdf5", "pipe.h5", "pipe"])
    outs = [tmp_path / "out" / str(i) / "o.zarr" for i in range(len(variants))]
    for o in outs:
        o.parent.mkdir(parents=True)
    results = fuzz_pool.map(
        [cli_job("import", "hdf5", p, o) for (_, p), o in zip(variants, outs, strict=True)],
        timeout=20.0,
    )
    tally = Tally("hdf5 special")
    for (name, _), out, result in zip(variants, outs, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        if kind == "refused" and "not a regular file" not in result["stderr"]:
            tally.failures.append(f"{tally.family}/{name}: refused, but: {result['stderr'][-300:]}")
        elif kind == "refused" and result["seconds"] > 5:
            tally.failures.append(f"{tally.family}/{name}: refused after {result['seconds']:.1f} s")
        elif kind != "refused":
            tally.failures.append(f"{tally.family}/{name}: {kind}, expected a refusal")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 20
