"""export@<name>: the `exports` section validated as params.yaml is, and the stage script's
runner writing the same export as `s2 export` (the same library function)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import yaml

from pipeline.config import ConfigError, export_stage, parse_params
from pipeline.exports import FORMATS
from pipeline.stages.export import STAGE
from pipeline.stages.runner import main as stage_main


def _params(**exports: Any) -> dict[str, Any]:
    return {
        "sources": {"s": {"kind": "hdf5", "path": "x.hdf5"}},
        "variants": {"v": {"source": "s", "prompt": "rice. bowl."}},
        "exports": exports,
    }


def test_exports_section_is_validated() -> None:
    params = parse_params(_params(v_rm={"variant": "v", "to": "robomimic"}))
    cfg = export_stage(params, "v_rm")
    assert (cfg.variant, cfg.to, cfg.rgb) == ("v", "robomimic", True)
    assert parse_params(_params()).exports == {}
    bad = {
        "exports.e.variant names 'w', which is not in variants (v)": {
            "variant": "w",
            "to": "robomimic",
        },
        "exports.e.to is 'zip'; allowed: 'diffusion-policy', 'robomimic', 'lerobot'": {
            "variant": "v",
            "to": "zip",
        },
        "unknown key exports.e.rbg": {"variant": "v", "to": "robomimic", "rbg": False},
        "exports.e.rgb must be bool": {"variant": "v", "to": "robomimic", "rgb": "no"},
    }  # fmt: skip
    for message, section in bad.items():
        with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
            parse_params(_params(e=section))
    with pytest.raises(ConfigError, match="export name 'Bad Name' is not allowed"):
        parse_params(_params(**{"Bad Name": {"variant": "v", "to": "robomimic"}}))
    with pytest.raises(ConfigError, match="no export 'nope' under exports"):
        export_stage(params, "nope")
    assert list(FORMATS) == ["diffusion-policy", "robomimic", "lerobot"]


@pytest.mark.slow
def test_stage_script_writes_the_export(gt_dataset: Path, tmp_path: Path, run_cli: Any) -> None:
    data = _params(
        v_rm={"variant": "v", "to": "robomimic"},
        v_dp={"variant": "v", "to": "diffusion-policy", "rgb": False},
    )
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(data))
    common = ["--dataset", str(gt_dataset), "--params", str(tmp_path / "params.yaml")]
    out = tmp_path / "data" / "exports"
    assert stage_main(STAGE, ["v_rm", *common, "--out", str(out / "v_rm")]) == 0
    assert stage_main(STAGE, ["v_dp", *common, "--out", str(out / "v_dp")]) == 0
    # A rerun replaces its own output, as DVC's stages do.
    assert stage_main(STAGE, ["v_rm", *common, "--out", str(out / "v_rm")]) == 0
    rc, _, _ = run_cli("export", gt_dataset, "--to", "robomimic", tmp_path / "cli.hdf5")
    assert rc == 0
    with h5py.File(out / "v_rm") as a, h5py.File(tmp_path / "cli.hdf5") as b:
        for demo in b["data"]:
            for key in b["data"][demo]["obs"]:
                np.testing.assert_array_equal(
                    a["data"][demo]["obs"][key][()], b["data"][demo]["obs"][key][()]
                )
    assert (out / "v_dp" / ".zgroup").is_file()
    assert not any("image" in p.name for p in (out / "v_dp" / "data").iterdir())  # rgb: false
    assert stage_main(STAGE, ["nope", *common, "--out", str(out / "nope")]) == 2


def test_stage_takes_a_lerobot_rate(gt_dataset: Path, tmp_path: Path, capsys: Any) -> None:
    """A source with no rate on record exports to LeRobot at `exports.<n>.fps`; without it, the
    one-line refusal names the key; `fps` on another format is refused."""
    data = _params(
        v_lr={"variant": "v", "to": "lerobot", "fps": 15},
        v_none={"variant": "v", "to": "lerobot"},
        v_rm={"variant": "v", "to": "robomimic", "fps": 15},
    )
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(data))
    common = ["--dataset", str(gt_dataset), "--params", str(tmp_path / "params.yaml")]
    out = tmp_path / "data" / "exports"
    assert stage_main(STAGE, ["v_lr", *common, "--out", str(out / "v_lr")]) == 0
    info = json.loads((out / "v_lr" / "meta" / "info.json").read_text())
    assert info["fps"] == 15
    capsys.readouterr()
    assert stage_main(STAGE, ["v_none", *common, "--out", str(out / "v_none")]) == 2
    assert "exports.<name>.fps" in capsys.readouterr().err
    assert stage_main(STAGE, ["v_rm", *common, "--out", str(out / "v_rm")]) == 2
    assert "taken by lerobot only" in capsys.readouterr().err
    assert not (out / "v_none").exists() and not (out / "v_rm").exists()
