"""Outputs that must not be overwritten, options that must not be ignored, a disk that fills.

- Pictures: `s2 preview` (PNG and MP4) and `s2 features` (an image, a store) with something
  already at `--out` (a picture, a text file, an empty file, random bytes, folders, a store,
  links to each, a dangling link), with and without `--force`: refused unless `--force` and it
  is a picture (the one rule, `check_output`), and then what was there is untouched; a link is
  replaced as a link, its target untouched.
- `--crf` with a lossless codec (`--images` left out, jpegxl, zstd, lz4): refused, naming it.
- A full disk at the last few KB (tmpfs sizes just under what each output needs, and too few
  inodes), for the store writers, the previews and the sample writers: one line naming the
  output, nothing left on the disk.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from pipeline.cli import main
from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.store.outputs import is_picture
from tests.fuzz import Pool, Tally, call_job, cli_job, verdict
from tests.store.test_hostile_reads import error_line

PROMPT = "rice. bowl."


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A sample file, its import, a ground-truth dataset of it, a frame as a PNG."""
    root = tmp_path_factory.mktemp("outputs")
    src = write_sample_hdf5(
        root / "s.hdf5", demos=2, seed=5, frames=8, cameras=("robot0_eye_in_hand",), size=24
    )
    imp, dep, msk, ds = (root / f"{n}.zarr" for n in ("imported", "depth", "mask", "dataset"))
    gt = ["--local", "--method", "ground_truth"]
    for argv in (
        ["import", "hdf5", src, imp],
        ["depth", imp, dep, *gt],
        ["segment", imp, msk, "--prompt", PROMPT, *gt],
        ["assemble", ds, "--imported", imp, "--depth", dep, "--mask", msk],
    ):
        assert main([str(a) for a in argv]) == 0
    frame = root / "frame.png"
    Image.fromarray(np.full((24, 24, 3), 90, np.uint8)).save(frame)
    return {"hdf5": src, "imported": imp, "dataset": ds, "frame": frame, "root": root}


# ---------------------------------------------------------------------------------------------
# Pictures that are there already


def _picture(path: Path) -> None:
    fmt = {".mp4": None, ".jpg": "JPEG"}.get(path.suffix, "PNG")
    if fmt is None:  # a real (tiny) MP4, as OpenCV writes it
        import cv2

        w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), 5.0, (16, 16))
        for _ in range(3):
            w.write(np.zeros((16, 16, 3), np.uint8))
        w.release()
    else:
        Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(path, format=fmt)


def _store(path: Path) -> None:
    path.mkdir()
    (path / "zarr.json").write_text(json.dumps({"zarr_format": 3, "node_type": "group"}))


THERE: dict[str, tuple[Callable[[Path], None], bool]] = {  # what is at --out; may --force?
    "picture": (_picture, True),
    "text": (lambda p: p.write_text("my notes\n"), False),
    "empty-file": (lambda p: p.write_bytes(b""), False),
    "random-bytes": (lambda p: p.write_bytes(np.random.default_rng(1).bytes(300)), False),
    "folder": (lambda p: [p.mkdir(), (p / "a.txt").write_text("a")], False),
    "empty-folder": (lambda p: p.mkdir(), False),
    "store": (_store, False),
    "link-to-picture": (lambda p: _link(p, _picture), True),
    "link-to-text": (lambda p: _link(p, lambda t: t.write_text("x")), False),
    "dangling-link": (lambda p: p.symlink_to(p.parent / "gone"), True),
}


def _link(path: Path, make: Callable[[Path], None]) -> None:
    target = path.parent / f"target{path.suffix}"
    make(target)
    path.symlink_to(target)


def _snapshot(path: Path) -> Any:
    """What is at `path` (and a link's target), to tell that a refusal left it untouched."""
    if path.is_symlink():
        target = Path(os.readlink(path))
        return ("link", str(target), _snapshot(target) if target.exists() else None)
    if path.is_dir():
        return ("dir", sorted((p.name, p.read_bytes()) for p in path.iterdir() if p.is_file()))
    return ("file", path.read_bytes()) if path.exists() else None


@pytest.mark.slow  # generated variants, each an s2 command (about 20 s)
def test_pictures_there_already(
    made: dict[str, Path], tiny: Path, tmp_path: Path, fuzz_pool: Pool
) -> None:
    commands: dict[str, Callable[[Path], list[str | Path]]] = {
        "preview-png": lambda out: ["preview", made["dataset"], "--out", out, "--frames", "2"],
        "preview-mp4": lambda out: ["preview", made["dataset"], "--episode", "0", "--out", out],
        "features-image": lambda out: [
            *("features", made["frame"], "--prompt", PROMPT, "--models-dir", tiny, "--out", out)
        ],
        "features-store": lambda out: [
            *("features", made["imported"], "--prompt", PROMPT, "--frames", "0", "3"),
            *("--models-dir", tiny, "--out", out),
        ],
    }
    suffix = {"preview-png": ".png", "preview-mp4": ".mp4", "features-image": ".png"}
    variants, jobs = [], []
    for cmd, argv in commands.items():
        for there, (make, replaceable) in THERE.items():
            for force in (False, True):
                folder = tmp_path / f"{cmd}-{there}-{force}"
                folder.mkdir()
                out = folder / f"out{suffix.get(cmd, '.jpg')}"
                make(out)
                variants.append((f"{cmd}/{there}/{'force' if force else 'plain'}", out))
                jobs.append(
                    cli_job(*argv(out), *(["--force"] if force else []))
                    | {"expect": force and replaceable}
                )
    before = [_snapshot(out) for _, out in variants]
    results = fuzz_pool.map(jobs)
    tally = Tally("pictures there")
    for (name, out), job, was, result in zip(variants, jobs, before, results, strict=True):
        # `s2 features` prints the smoke models' warning as a line of its own, by design.
        err = result.get("stderr") or ""
        result["stderr"] = "".join(
            line for line in err.splitlines(True) if not line.startswith("SMOKE MODELS")
        )
        kind = verdict(result, None)
        tally.add(name, kind, result)
        beside = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
        if beside:
            tally.failures.append(f"{name}: left {beside}")
        if kind == "refused":
            if job["expect"]:
                tally.failures.append(
                    f"{name}: refused a picture with --force: {error_line(result)}"
                )
            if _snapshot(out) != was:
                tally.failures.append(f"{name}: refused, but changed what was at {out.name}")
            if str(out) not in error_line(result):
                tally.failures.append(
                    f"{name}: the error does not name {out}: {error_line(result)}"
                )
        elif kind == "imported":
            if not job["expect"]:
                tally.not_exact(name, f"replaced {was[0] if was else 'nothing'} at --out")
            elif out.is_symlink() or not is_picture(out):
                tally.not_exact(name, "--out is not the new picture")
            elif was[0] == "link" and was[2] is not None and _snapshot(Path(was[1])) != was[2]:
                tally.not_exact(name, "the link's target changed")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 50 and tally.counts["exact imports"] >= 10


# ---------------------------------------------------------------------------------------------
# --crf without a lossy codec


def test_crf_without_a_lossy_codec(made: dict[str, Path], tmp_path: Path, fuzz_pool: Pool) -> None:
    rng = np.random.default_rng(23)
    variants, jobs = [], []
    for i in range(30):
        images = [None, "jpegxl", "zstd", "lz4", "h264"][i % 5]
        crf = int(rng.integers(-4, 60))
        out = tmp_path / f"{i:02d}" / "out.zarr"
        out.parent.mkdir()
        argv: list[str | Path] = ["import", "hdf5", made["hdf5"], out, "--crf", str(crf)]
        if images:
            argv += ["--images", images]
        variants.append((f"{i:02d}-{images or 'default'}-crf{crf}", out, images, crf))
        jobs.append(cli_job(*argv))
    results = fuzz_pool.map(jobs)
    tally = Tally("crf")
    for (name, out, images, crf), result in zip(variants, results, strict=True):
        kind = verdict(result, out)
        tally.add(name, kind, result)
        lossy_in_range = images == "h264" and 0 <= crf <= 51
        line = error_line(result)
        if kind == "refused" and lossy_in_range:
            tally.failures.append(f"{name}: refused a valid --crf: {line}")
        if kind == "refused" and "crf" not in line:
            tally.failures.append(f"{name}: the error does not name --crf: {line}")
        if kind == "imported":
            attrs = json.loads((out / "zarr.json").read_text())["attributes"]
            storage = attrs["params"]["storage"]
            if not lossy_in_range:
                tally.not_exact(name, "--crf accepted without a lossy codec")
            elif storage != {"images": "h264", "crf": crf, "chunk_frames": None}:
                tally.not_exact(name, f"stored with {storage}")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 20


# ---------------------------------------------------------------------------------------------
# A full disk


def _can_mount_tmpfs() -> bool:
    if not shutil.which("unshare"):
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
        capture_output=True,
    )
    return probe.returncode == 0


def _pages(folder: Path) -> int:
    """What a written output costs a tmpfs, in 4 KiB pages: its files' data."""
    return sum(-(-p.stat().st_size // 4096) for p in folder.rglob("*") if p.is_file()) + (
        -(-folder.stat().st_size // 4096) if folder.is_file() else 0
    )


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="cannot mount a small tmpfs (unshare -rm)")
@pytest.mark.slow
def test_a_disk_full_at_the_last_few_kb(made: dict[str, Path], tmp_path: Path) -> None:
    writers: dict[str, Callable[[Path], list[str | Path]]] = {
        "import": lambda out: ["import", "hdf5", made["hdf5"], out / "o.zarr"],
        "depth": lambda out: [
            *("depth", made["imported"], out / "o.zarr", "--local", "--method", "ground_truth")
        ],
        "preview-png": lambda out: ["preview", made["dataset"], "--out", out / "o.png"],
        "preview-mp4": lambda out: [
            *("preview", made["dataset"], "--episode", "1", "--out", out / "o.mp4")
        ],
        "sample-hdf5": lambda out: [
            *("sample", "hdf5", out / "o.hdf5", "--demos", "1", "--frames", "6")
        ],
        "sample-bags": lambda out: ["sample", "bags", out / "o", "--episodes", "1"],
    }
    env = {**os.environ, "S2_CACHE_DIR": str(tmp_path / "cache"), "TQDM_DISABLE": "1"}
    (tmp_path / "logs").mkdir()
    pool = Pool(2, env, tmp_path / "logs", prefix=["unshare", "-rm"])
    try:
        sizes: dict[str, int] = {}  # pages each output takes, written on the real disk
        for name, argv in writers.items():
            ref = tmp_path / "ref" / name
            ref.mkdir(parents=True)
            assert main([str(a) for a in argv(ref)]) == 0
            sizes[name] = _pages(ref)
        rng = np.random.default_rng(29)
        variants, jobs = [], []
        for name, argv in writers.items():
            # Just under and at what it needs (the last few KB), a few pages, too few inodes.
            picks = [("pages", sizes[name] - int(k)) for k in rng.integers(0, 4, 3)]
            picks += [("pages", int(rng.integers(1, 3))), ("inodes", int(rng.integers(2, 12)))]
            for what, n in picks:
                disk = tmp_path / "disks" / f"{name}-{what}-{n}-{len(variants)}"
                disk.mkdir(parents=True)
                size, inodes = (f"{max(1, n) * 4}k", 400) if what == "pages" else ("4m", n)
                argv_s = [str(a) for a in argv(disk)]
                variants.append((f"{name}/{what}={n}", disk))
                jobs.append(call_job("on_small_disk", str(disk), size, inodes, argv_s))
        results = pool.map(jobs)
    finally:
        pool.close()
    tally = Tally("full disk")
    for (name, disk), result in zip(variants, results, strict=True):
        if result.get("traceback") and result.get("value") is None:
            tally.add(name, "traceback", {"traceback": result["traceback"]})
            continue
        run = result.get("value") or result
        kind = verdict(run, None)
        tally.add(name, kind, run)
        line = error_line(run)
        if kind == "refused":
            if str(disk) not in line or not ("no space left" in line or "full disk" in line):
                tally.failures.append(f"{name}: the error does not name the output: {line}")
            if run["left"]:
                tally.failures.append(f"{name}: left {run['left']} on the disk")
        elif kind == "imported" and len(run["left"]) != 1:
            tally.not_exact(name, f"the disk holds {run['left']}")
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert tally.counts["clean refusals"] >= 20
