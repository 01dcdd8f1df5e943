"""dvc.yaml's code deps are the import closure of each stage's script (scripts/stage_deps.py),
and with real DVC an edit inside a stage's closure makes it stale while one outside does not."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from pipeline.samples.hdf5 import write_sample_hdf5
from scripts import stage_deps
from tests.conftest import REPO
from tests.dvc_repo import dvc, make_dvc_repo, run

PARAMS = """\
models:
  dir: weights
  detector: {id: IDEA-Research/grounding-dino-tiny, revision: main}
  segmenter: {id: facebook/sam2.1-hiera-tiny, revision: main}
  depth: {id: depth-anything/Depth-Anything-V2-Small-hf, revision: main}
sources:
  rice: {kind: hdf5, path: data/raw/rice.hdf5, cameras: [robot0_eye_in_hand_image]}
variants: {}
experiments: {}
exports: {}
"""


def _code(dvc_file: str = "dvc.yaml") -> dict[str, set[str]]:
    doc = stage_deps._yaml().load((REPO / dvc_file).read_text())
    return {s.name: set(s.code) for s in stage_deps.stages_of(dvc_file, doc)}


@pytest.mark.slow
def test_dvc_yaml_code_deps_are_the_import_closure() -> None:
    problems = stage_deps.run(write=False)
    assert not problems, "\n".join([*problems, "fix: python scripts/stage_deps.py --write"])


@pytest.mark.slow
def test_closure_follows_lazy_imports_packages_and_the_codec_package() -> None:
    code = _code()
    # run_stage imports pipeline.sources inside a function; that package picks its importer
    # with importlib from a dict of module names; store/codecs.py chooses the codec.
    for path in (
        "pipeline/__init__.py",
        "pipeline/sources/__init__.py",
        "pipeline/sources/hdf5/importer.py",
        "pipeline/store/codecs.py",
        "s2-zarr-codecs/s2_zarr_codecs/__init__.py",
        "stages/import_source.py",
    ):
        assert path in code["import"], path
    assert "trainer/model.py" not in code["import"]
    assert "stages/train.py" not in code["import"]
    assert {"trainer/model.py", "trainer/__init__.py"} <= code["train"]
    transfer = _code("benchmarks/dvc/dvc.yaml")["transfer"]
    assert {"../transfer.py", "../../trainer/sim.py", "../../pipeline/store/reader.py"} <= transfer


@pytest.mark.slow  # dvc repro
def test_dvc_status_follows_the_closure(tmp_path: Path) -> None:
    repo = make_dvc_repo(tmp_path / "repo", PARAMS)
    write_sample_hdf5(repo / "data/raw/rice.hdf5", instance="rice", demos=2, seed=1, frames=4)
    assert "Running stage 'import@rice'" in dvc(repo, "repro", "import").stdout
    assert json.loads(dvc(repo, "status", "--json", "import").stdout) == {}

    # Every module of the repository a real run loads is in the static closure.
    wrapper = (
        "import json, runpy, sys\n"
        "sys.argv = ['stages/import_source.py', 'rice', '--out', 'probe.zarr']\n"
        "try:\n"
        "    runpy.run_path(sys.argv[0], run_name='__main__')\n"
        "except SystemExit as exc:\n"
        "    assert not exc.code, exc.code\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    loaded = json.loads(run(repo, sys.executable, "-c", wrapper).stdout.splitlines()[-1])
    files = {stage_deps.module_file(m, None) for m in loaded}
    used = {str(f.relative_to(REPO)) for f in files if f is not None}
    assert "pipeline/sources/hdf5/importer.py" in used and "pipeline/store/codecs.py" in used
    assert used - _code()["import"] == set()

    # Outside the import stage's closure: the stage stays up to date.
    with (repo / "trainer/model.py").open("a") as f:
        f.write("# an edit\n")
    assert json.loads(dvc(repo, "status", "--json", "import").stdout) == {}
    # Inside it (the codec choice, which no hand-kept list had): the stage is stale.
    with (repo / "pipeline/store/codecs.py").open("a") as f:
        f.write("# an edit\n")
    assert json.loads(dvc(repo, "status", "--json", "import").stdout) == {
        "import@rice": [{"changed deps": {"pipeline/store/codecs.py": "modified"}}]
    }
