"""params.yaml validation: every mistake names its key."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from pipeline.config import (
    BagSourceConfig,
    ExperimentConfig,
    Hdf5SourceConfig,
    load_params,
    nest_experiment,
    parse_params,
    parse_section,
)
from pipeline.config.edit import add_variant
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
                "experiments": {"e": {"variant": "v", "train": {}, "eval": {"eval_on": ["w"]}}},
            },
            "experiments.e.eval.eval_on names 'w'",
        ),
        ([1, 2], "must be a mapping"),
        ({"depth": {"batch_size": 0}}, "depth.batch_size is 0; it must be between 1 and 1024"),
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


def _with(exp: object) -> dict[str, object]:
    """A params mapping whose one experiment, `e`, is `exp`."""
    return {
        "sources": {"s": {"kind": "hdf5", "path": "x"}},
        "variants": {"v": {"source": "s", "prompt": "rice."}},
        "experiments": {"e": exp},
    }


@pytest.mark.parametrize(
    ("exp", "message"),
    [
        (
            {"variant": "v", "train": {"stepz": 5}, "eval": {}},
            "params.yaml: unknown key experiments.e.train.stepz (known keys: obs, camera,",
        ),
        (
            {"variant": "v", "train": {}, "eval": {"eval_windowz": 5}},
            "unknown key experiments.e.eval.eval_windowz (known keys: eval_on, inference_steps, "
            "eval_windows)",
        ),
        (
            {"variant": "v", "train": {"eval_on": ["v"]}, "eval": {}},
            "experiments.e.train.eval_on is in the wrong place: it belongs in experiments.e.eval "
            "(only evaluate@ reads it)",
        ),
        (
            {"variant": "v", "train": {}, "eval": {"steps": 5}},
            "experiments.e.eval.steps is in the wrong place: it belongs in experiments.e.train "
            "(train@ reads it)",
        ),
        (  # the old flat shape
            {"variant": "v", "steps": 5, "train": {}, "eval": {}},
            "experiments.e.steps is in the wrong place: it belongs in experiments.e.train",
        ),
        (
            {"train": {"variant": "v"}, "eval": {}},
            "experiments.e.train.variant is in the wrong place: it belongs in experiments.e",
        ),
        (
            {"variant": "v", "trian": {}, "train": {}, "eval": {}},
            "unknown key experiments.e.trian (known keys: variant, device, threads, train, eval)",
        ),
        (
            {"variant": "v", "train": {}},
            "missing required key experiments.e.eval; write `eval: {}` if it sets nothing "
            "(dvc.yaml lists it, and DVC refuses a listed key that is missing)",
        ),
        ({"variant": "v", "eval": {}}, "missing required key experiments.e.train; write"),
        ({"train": {}, "eval": {}}, "missing required key experiments.e.variant"),
        ({"variant": "v", "train": [1], "eval": {}}, "experiments.e.train must be a mapping"),
        (
            {"variant": "v", "train": {"steps": "5"}, "eval": {}},
            "experiments.e.train.steps must be int, got '5'",
        ),
        (
            {"variant": "v", "train": {}, "eval": {"eval_windows": 0}},
            "experiments.e.eval.eval_windows is 0; it must be at least 1",
        ),
        ("v", "experiments.e must be a mapping, got 'v'"),
    ],
)
def test_experiment_keys_are_named_in_their_dict(exp: object, message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        parse_params(_with(exp))


def test_an_experiment_is_its_defaults_and_two_dicts() -> None:
    e = parse_params(_with({"variant": "v", "train": {}, "eval": None})).experiments["e"]
    assert e == ExperimentConfig(variant="v")  # `eval:` left empty reads as {}
    flat = {"variant": "v", "obs": ["rgb"], "steps": 7, "eval_windows": 3, "device": "cpu"}
    nested = nest_experiment(flat)
    assert nested == {
        "variant": "v",
        "device": "cpu",
        "train": {"obs": ["rgb"], "steps": 7},
        "eval": {"eval_windows": 3},
    }
    e = parse_params(_with(nested)).experiments["e"]
    assert e == parse_section(ExperimentConfig, flat, "flat")  # the trainer's flat dataclass
    assert (e.obs, e.steps, e.eval_windows, e.device, e.lr) == (["rgb"], 7, 3, "cpu", 1e-4)


ADDED = """\
  s2_rice_seed1:
    variant: rice
    train: {<<: *sample, seed: 1}
    eval: {eval_on: [cereal], eval_windows: 128}
"""


def test_an_experiment_differing_in_one_key_is_four_lines(tmp_path: Path) -> None:
    """The repository's params.yaml, and an experiment that is s2_rice with another seed."""
    text = (REPO / "params.yaml").read_text()
    assert text.rstrip().splitlines()[-1].startswith("    eval:")  # experiments come last
    assert len(ADDED.splitlines()) == 4
    (tmp_path / "params.yaml").write_text(text + ADDED)
    params = load_params(tmp_path / "params.yaml")
    s2 = params.experiments["s2_rice"]
    assert params.experiments["s2_rice_seed1"] == dataclasses.replace(s2, seed=1)
    assert s2.seed == 0 and s2.steps == 100 and params.experiments["rgb_rice"].steps == 100


def test_variant_add_keeps_the_repository_params_but_its_line(tmp_path: Path) -> None:
    """The experiments' anchor, merge keys and comments stay (tests/config/test_edit.py: the
    same byte for byte)."""
    file = tmp_path / "params.yaml"
    file.write_text((REPO / "params.yaml").read_text())
    add_variant(file, "wheat", prompt="wheat. bowl.", from_variant="rice")
    old, new = (REPO / "params.yaml").read_text().splitlines(), file.read_text().splitlines()
    added = [line for line in new if line not in old]
    assert added == ['  wheat: {source: scoop_rice, prompt: "wheat. bowl."}']  # as its neighbours
    assert [line for line in new if line not in added] == old
    assert load_params(file).experiments == load_params(REPO / "params.yaml").experiments
