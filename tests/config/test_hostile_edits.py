"""Hostile `--params` paths and `s2 variant add --camera` names, each run as a real `s2` command
in a fuzz worker (tests/fuzz.py): every one refused with one line (exit 2), nothing written,
params.yaml untouched; never read as the defaults, never a hang (a FIFO), never a traceback.

- `--params` naming a folder, a missing file, a FIFO, a device, a dangling link or a link to a
  folder, given to every command taking `--params` (8 commands x 6 kinds), and to the stage
  scripts (which read `--params` with the same function);
- `--camera` naming no camera of the source (a misspelling, a low-dim or depth key, another
  source's camera, odd text), for sources that list their cameras (HDF5 `cameras`, a bag
  folder's `image_key`) and one that leaves them to the file (checked in its imported store).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

from pipeline.samples.hdf5 import write_sample_hdf5
from pipeline.sources.hdf5 import import_hdf5
from pipeline.stages.depth import STAGE as DEPTH_STAGE
from pipeline.stages.runner import main as stage_main
from tests.conftest import hdf5_source
from tests.fuzz import Pool, Tally, cli_job, verdict

BAD_KINDS = ("folder", "missing", "fifo", "device", "dangling_link", "link_to_folder")
EXPECTED = {  # what the one line says, by kind
    "folder": "is a folder; give the params file",
    "missing": "not found; give an existing params file",
    "fifo": "is not a regular file",
    "device": "is not a regular file",
    "dangling_link": "not found; give an existing params file",
    "link_to_folder": "is a folder; give the params file",
}


def _bad_params(root: Path, kind: str) -> Path:
    path = root / kind / "params.yaml"
    path.parent.mkdir(parents=True)
    if kind == "folder":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "device":
        path = Path(os.devnull)  # reads as empty: once taken for a params file of defaults
    elif kind == "dangling_link":
        path.symlink_to(root / kind / "gone.yaml")
    elif kind == "link_to_folder":
        (root / kind / "dir").mkdir()
        path.symlink_to(root / kind / "dir")
    return path


def _commands(out: Path, params: Path) -> dict[str, list[str | Path]]:
    p = ["--params", params]
    return {
        "depth": ["depth", out.parent / "in.zarr", out, "--local", *p],
        "segment": ["segment", out.parent / "in.zarr", out, "--prompt", "rice.", "--local", *p],
        "assemble": ["assemble", out, "--imported", "i", "--depth", "d", "--mask", "m", *p],
        "variant_add": ["variant", "add", "x", "--source", "s", "--prompt", "x.", *p],
        "variant_list": ["variant", "list", "--no-status", *p],
        "features": ["features", out.parent / "in.png", "--prompt", "x.", "--out", out, *p],
        "models_download": ["models", "download", "--dir", out, *p],
        "check": ["check", *p],
    }


@pytest.mark.slow  # generated variants, each an s2 command (about 10 s)
def test_params_that_are_no_params_file_are_refused(tmp_path: Path, fuzz_pool: Pool) -> None:
    jobs, meta = [], []
    for kind in BAD_KINDS:
        params = _bad_params(tmp_path / "params", kind)
        for name, argv in _commands(tmp_path / "outs" / kind / "out.zarr", params).items():
            out = tmp_path / "outs" / kind / "out.zarr"
            out.parent.mkdir(parents=True, exist_ok=True)
            jobs.append(cli_job(*argv))
            meta.append((f"{name}/{kind}", kind, out))
    assert len(jobs) == 48
    results = fuzz_pool.map(jobs, timeout=30)
    tally = Tally("params-path")
    for (name, kind, out), result in zip(meta, results, strict=True):
        v = verdict(result, out)
        if v == "refused" and EXPECTED[kind] not in result["stderr"]:
            v = "bad exit"  # refused, but not saying why
        tally.add(name, "refused" if v == "refused" else v, result)
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    for kind in BAD_KINDS:  # nothing was written anywhere
        assert list((tmp_path / "outs" / kind).iterdir()) == []


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_stage_scripts_refuse_them_too(tmp_path: Path, kind: str, capsys) -> None:
    from stages.check import main as check_main

    params = _bad_params(tmp_path, kind)
    out = tmp_path / "d.zarr"
    argv = ["s", "--imported", str(tmp_path / "i.zarr"), "--out", str(out), "--params", str(params)]
    assert stage_main(DEPTH_STAGE, argv) == 2
    assert check_main(["--params", str(params), "--out", str(tmp_path / "checked")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and EXPECTED[kind] in err[0] and EXPECTED[kind] in err[1], err
    assert err[0].startswith("depth@s: error: ") and err[1].startswith("check: error: ")
    assert not out.exists() and not (tmp_path / "checked").exists()


CAMERAS = ["robot0_eye_in_hand_image", "robot0_agentview_left_image"]
NOT_CAMERAS = [
    "nope",
    "robot0_eye_in_hand",  # the base name, not the array
    "ROBOT0_EYE_IN_HAND_IMAGE",
    "robot0_eye_in_hand_image ",
    "robot0_eef_pos",  # a low-dim key
    "robot0_eye_in_hand_depth",  # a map
    "robot0_agentview_right_image",  # in the file, but not imported by this source
    "cam_image",  # the bag source's camera
    "../robot0_eye_in_hand_image",
    "🙂",
]


@pytest.fixture(scope="module")
def camera_repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A params.yaml with three kinds of source, and the import of the one that lists no
    cameras where dvc.yaml's import@ writes it."""
    root = tmp_path_factory.mktemp("cameras")
    h5 = root / "data/raw/s.hdf5"
    write_sample_hdf5(h5, instance="rice", demos=1, seed=1, frames=3)
    (root / "data/imported").mkdir()
    import_hdf5(hdf5_source(h5, cameras=CAMERAS), root / "data/imported/open.zarr")
    params = {
        "sources": {
            "listed": {"kind": "hdf5", "path": "data/raw/s.hdf5", "cameras": CAMERAS},
            "open": {"kind": "hdf5", "path": "data/raw/s.hdf5"},  # every camera of the file
            "unbuilt": {"kind": "hdf5", "path": "data/raw/s.hdf5"},
            "bag": {
                "kind": "bags",
                "path": "data/raw/b",
                "fps": 10,
                "image_topic": "/cam",
                "image_key": "cam_image",
            },
        },
        "variants": {"rice": {"source": "listed", "prompt": "rice. bowl."}},
    }
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return root


@pytest.mark.slow
def test_variant_add_refuses_cameras_its_source_has_not(camera_repo: Path, fuzz_pool: Pool):
    file = camera_repo / "params.yaml"
    before = file.read_bytes()
    have = {"listed": CAMERAS, "open": CAMERAS, "bag": ["cam_image"]}
    jobs, meta = [], []
    for source, cams in have.items():
        for bad in NOT_CAMERAS:
            if bad in cams:
                continue
            for given in ([bad], [cams[0], bad]):  # alone, or after a good one
                argv = ["variant", "add", "n", "--source", source, "--prompt", "x.", "--params"]
                argv += [str(file), *(a for c in given for a in ("--camera", c))]
                jobs.append(cli_job(*argv))
                meta.append((f"{source}/{bad!r}/{len(given)}", source, cams))
    assert len(jobs) >= 40
    tally = Tally("variant-camera")
    for (name, source, cams), result in zip(meta, fuzz_pool.map(jobs, timeout=30), strict=True):
        v = verdict(result, None)
        said = f"not a camera of source {source} (its cameras: {', '.join(cams)})"
        if v == "refused" and said not in result["stderr"]:
            v = "bad exit"
        tally.add(name, v, result)
        assert file.read_bytes() == before, name
    tally.record()
    assert not tally.failures, "\n".join(tally.failures)
    assert sorted(p.name for p in camera_repo.iterdir()) == ["data", "params.yaml"]


def test_variant_add_takes_the_sources_cameras(
    camera_repo: Path, run_cli, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    file = tmp_path / "params.yaml"
    file.write_bytes((camera_repo / "params.yaml").read_bytes())
    os.symlink(camera_repo / "data", tmp_path / "data")
    for i, (source, cam) in enumerate(
        [("listed", CAMERAS[1]), ("open", CAMERAS[0]), ("bag", "cam_image")]
    ):
        rc, _, err = run_cli(
            "variant", "add", f"v{i}", "--source", source, "--prompt", "x.", "--camera", cam,
            "--params", file,
        )  # fmt: skip
        assert rc == 0 and err == "", err
        assert yaml.safe_load(file.read_text())["variants"][f"v{i}"]["cameras"] == [cam]
    # Cameras that cannot be known yet (no list, no import): added, with a warning saying so.
    rc, _, err = run_cli(
        "variant", "add", "v9", "--source", "unbuilt", "--prompt", "x.", "--camera", "nope",
        "--params", file,
    )  # fmt: skip
    assert rc == 0 and "--camera not checked: source 'unbuilt' lists no cameras" in caplog.text


def test_a_hand_written_variant_naming_no_camera_is_refused(camera_repo: Path, tmp_path: Path):
    from pipeline.config import load_params
    from pipeline.errors import ConfigError

    file = tmp_path / "params.yaml"
    text = (camera_repo / "params.yaml").read_text()
    file.write_text(text.replace("source: listed", "source: bag\n    cameras: [robot0_x]"))
    with pytest.raises(ConfigError) as info:
        load_params(file)
    assert str(info.value) == (
        f"{file}: variants.rice.cameras names 'robot0_x', which is not a camera of source bag "
        "(its cameras: cam_image)"
    )
