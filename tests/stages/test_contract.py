"""One stage contract: every DVC stage, the trainer's included, is a `Stage` spec whose library
function has one shape, `build(section, *inputs, out, *, force, progress, **outputs) ->
Report`, and every stage script runs exactly the spec its dvc.yaml group names."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest
import yaml

from pipeline.stages import assemble, depth, export, importing, segment
from pipeline.stages.runner import Stage
from tests.conftest import REPO
from trainer.stages.evaluate import EVALUATE_STAGE
from trainer.stages.train import TRAIN_STAGE

SPECS: dict[str, Stage] = {
    s.group: s
    for s in (
        importing.STAGE,
        depth.STAGE,
        segment.STAGE,
        assemble.STAGE,
        export.STAGE,
        TRAIN_STAGE,
        EVALUATE_STAGE,
    )
}


@pytest.mark.parametrize("group", sorted(SPECS))
def test_every_stage_function_has_the_one_shape(group: str) -> None:
    spec = SPECS[group]
    params = list(inspect.signature(spec.build).parameters.values())
    positional = [p.name for p in params if p.kind is p.POSITIONAL_OR_KEYWORD]
    keywords = {p.name for p in params if p.kind is p.KEYWORD_ONLY}
    assert len(positional) == 1 + len(spec.inputs) + 1, positional  # section, inputs, out
    assert positional[-1] == "out" and positional[1:-1] == list(spec.inputs)
    assert {"force", "progress", *spec.outputs} <= keywords
    section = inspect.signature(spec.section).parameters
    assert len(section) >= 2  # (params, name)
    returns = inspect.signature(spec.build).return_annotation
    assert str(getattr(returns, "__name__", returns)).endswith("Report"), returns


def test_every_dvc_stage_script_runs_its_groups_spec() -> None:
    """stages/<script>.py imports its own stage module's spec (so its code deps are that
    module's), and the spec's group is the dvc.yaml group whose cmd runs the script."""
    groups = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    for group, body in groups.items():
        if group == "check":  # no NAME, no section: test_check_stage_comes_before_every_stage
            continue
        cmd = body["do"]["cmd"]
        script = REPO / cmd.split()[1]
        tree = ast.parse(script.read_text())
        imported = {
            (node.module, alias.name, alias.asname)
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom)
            for alias in node.names
        }
        specs = [m for m in imported if m[1].endswith("STAGE")]
        assert len(specs) == 1, (script, specs)
        module, name, _ = specs[0]
        spec = getattr(__import__(module, fromlist=[name]), name)
        assert spec is SPECS[group], (group, script)
        assert Path(cmd.split()[1]).stem == (spec.script or spec.group)
        assert body["do"].get("params"), group  # every stage names the params it reads


def test_check_stage_comes_before_every_stage() -> None:
    """The check stage depends on the whole params.yaml file (not keys of it), writes an
    uncached file that survives a failed check (persist), and every other stage's first dep
    is that file: DVC runs the check first whenever params.yaml changes, whatever the target."""
    groups = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    check = groups["check"]
    assert check["cmd"] == "python stages/check.py --out params.checked"
    assert check["deps"][0] == "params.yaml" and "params" not in check
    assert check["outs"] == [{"params.checked": {"cache": False, "persist": True}}]
    for group, body in groups.items():
        if group != "check":
            assert body["do"]["deps"][0] == "params.checked", group
    from stages.check import CHECKED

    assert (REPO / "params.checked").read_text() == CHECKED  # committed, as the stage writes it
