"""params.yaml validation: every mistake names its key."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from pipeline.config import BagSourceConfig, Hdf5SourceConfig, load_params, parse_params
from pipeline.errors import ConfigError
from tests.conftest import REPO


def test_repository_params_are_valid() -> None:
    params = load_params(REPO / "params.yaml")
    assert isinstance(params.sources["scoop_rice"], Hdf5SourceConfig)
    assert params.variants["cereal"].prompt == "cereal. bowl."
    assert params.segment.box_threshold == 0.35 and params.segment.text_threshold == 0.25


def test_kinds_select_their_section() -> None:
    p = parse_params(
        {
            "sources": {
                "a": {"kind": "hdf5", "path": "a.hdf5", "cameras": ["x_image"]},
                "b": {"kind": "bags", "path": "bags/", "fps": 10, "image_topic": "/cam"},
            }
        }
    )
    a, b = p.sources["a"], p.sources["b"]
    assert isinstance(a, Hdf5SourceConfig) and a.cameras == ["x_image"]
    assert isinstance(b, BagSourceConfig) and b.fps == 10.0


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"sources": {"a": {"kind": "hdf5", "path": "x", "camras": []}}},
            "unknown key sources.a.camras",
        ),
        ({"sourcse": {}}, "unknown key sourcse"),
        ({"sources": {"a": {"kind": "hdf5"}}}, "missing required key sources.a.path"),
        ({"sources": {"a": {"path": "x"}}}, "sources.a needs a 'kind' key"),
        ({"sources": {"a": {"kind": "zip", "path": "x"}}}, "sources.a.kind is 'zip'; allowed"),
        ({"depth": {"batch_size": "8"}}, "depth.batch_size must be int, got '8'"),
        ({"depth": {"normalize": "global"}}, "depth.normalize is 'global'; allowed: 'frame'"),
        ({"segment": {"box_threshold": True}}, "segment.box_threshold must be a number"),
        (
            {"sources": {"a": {"kind": "hdf5", "path": "x", "cameras": "cam"}}},
            "sources.a.cameras must be a list",
        ),
        (
            {"sources": {"../up": {"kind": "hdf5", "path": "x"}}},
            "source name '../up' is not allowed",
        ),
        (
            {"sources": {"Rice": {"kind": "hdf5", "path": "x"}}},
            "source name 'Rice' is not allowed",
        ),
        (
            {"variants": {"v": {"source": "nope", "prompt": "rice."}}},
            "variants.v.source is 'nope', which is not in sources",
        ),
        (
            {
                "sources": {"s": {"kind": "hdf5", "path": "x"}},
                "variants": {"v": {"source": "s", "prompt": "rice."}},
                "experiments": {"e": {"variant": "v", "eval_on": ["w"]}},
            },
            "experiments.e.eval_on names 'w'",
        ),
        ([1, 2], "must be a mapping"),
        ({"depth": {"batch_size": 0}}, "depth.batch_size is 0; it must be at least 1"),
        ({"segment": {"box_threshold": 1.5}}, "segment.box_threshold is 1.5; it must be between"),
        ({"depth": {"low": 0.9, "high": 0.1}}, "depth.low (0.9) must be below depth.high (0.1)"),
        ({"ray": {"actors": 0}}, "ray.actors is 0; it must be between 1 and 1024"),
        (
            {"sources": {"b": {"kind": "bags", "path": "x", "fps": 0, "image_topic": "/c"}}},
            "sources.b.fps is 0.0; it must be between",
        ),
        ({"sources": {"a": {"kind": "hdf5", "path": "x", 1: 2, "camras": 3}}}, "unknown key"),
    ],
)
def test_mistakes_name_the_key(data: object, message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        parse_params(data)


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_params(tmp_path / "params.yaml")
    bad = tmp_path / "params.yaml"
    (tmp_path / "dir.yaml").mkdir()
    with pytest.raises(ConfigError, match=r"dir\.yaml: is a folder; give the params file"):
        load_params(tmp_path / "dir.yaml")
    bad.write_text("sources: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_params(bad)
    bad.write_text("sources:\n  rice:\n    kind: hdf5\n    path: x\n    filterkey: train\n")
    with pytest.raises(ConfigError, match=f"{bad}: unknown key sources.rice.filterkey"):
        load_params(bad)
