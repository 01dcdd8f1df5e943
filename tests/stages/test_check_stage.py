"""`dvc repro` checks params.yaml first: the check stage of dvc.yaml, in a real DVC repository.

A misspelt section or key stops `dvc repro` with the s2 one-liner before any stage runs (where
DVC alone would say "Data and pipelines are up to date", or run the stage that reads the key);
a valid edit of a key no stage reads re-runs only the check, one of a key a stage reads the
check and that stage; a no-op `dvc repro` runs nothing and `dvc status` is clean.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest

from pipeline.samples.hdf5 import write_sample_hdf5
from stages.check import CHECKED
from tests.dvc_repo import dvc, make_dvc_repo, ran

pytestmark = pytest.mark.slow  # dvc repro in a real repository

PARAMS = """\
# One small recording; the models run in the stage's process.
models:
  dir: weights   # tiny smoke models
  depth: {id: depth-anything/Depth-Anything-V2-Small-hf, revision: main}   # dvc.yaml lists it
sources:
  rice: {kind: hdf5, path: data/raw/rice.hdf5, cameras: [robot0_eye_in_hand_image]}
depth: {normalize: frame, batch_size: 8}
variants: {}
ray: {enabled: false, address: null, actors: 1}
experiments: {}
exports: {}
"""


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory, tiny: Path) -> Path:
    root = make_dvc_repo(tmp_path_factory.mktemp("check"), PARAMS)
    write_sample_hdf5(root / "data/raw/rice.hdf5", instance="rice", demos=2, seed=1, frames=4)
    shutil.copytree(tiny, root / "weights")
    res = dvc(root, "repro")
    assert ran(res) == {"check", "import@rice", "depth@rice"}
    assert res.stdout.index("Running stage 'check'") < res.stdout.index("Running stage 'import")
    return root


def _params(repo: Path, text: str) -> None:
    (repo / "params.yaml").write_text(text)


def test_a_noop_repro_runs_nothing(repo: Path) -> None:
    lock = (repo / "dvc.lock").read_text()
    start = time.perf_counter()
    res = dvc(repo, "repro")
    took = time.perf_counter() - start
    assert ran(res) == set() and "Data and pipelines are up to date" in res.stdout
    assert json.loads(dvc(repo, "status", "--json").stdout) == {}
    assert (repo / "dvc.lock").read_text() == lock
    assert (repo / "params.checked").read_text() == CHECKED
    assert took < 30, took  # generous on a loaded machine; measured ~1.3 s (docs/reliability.md)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (  # a misspelt section: no stage lists it, so DVC alone would run nothing
            ("depth: {", "depht: {"),
            "unknown key depht (known keys: sources, models, depth, segment, variants, ray, "
            "cache, experiments, exports)",
        ),
        (  # a misspelt key of a section depth@ reads: DVC alone would run depth@rice
            ("batch_size: 8", "batchsize: 8"),
            "unknown key depth.batchsize (known keys: method, normalize, low, high, "
            "batch_size, device)",
        ),
        (  # a misspelt source key: DVC alone would run import@rice
            ("cameras: [", "camras: ["),
            "unknown key sources.rice.camras (known keys: kind, path, cameras, lowdim, "
            "filter_key, on_nonfinite, storage)",
        ),
        (  # a misspelt experiment key, in an experiment whose stages cannot run yet
            (
                "experiments: {}",
                "experiments:\n  e:\n    variant: v\n    devcie: cpu\n    train: {}\n    eval: {}",
            ),
            "unknown key experiments.e.devcie (known keys: variant, device, threads, train, eval)",
        ),
    ],
)
def test_a_misspelt_key_stops_repro_before_any_stage(
    repo: Path, edit: tuple[str, str], message: str
) -> None:
    lock = (repo / "dvc.lock").read_text()
    text = PARAMS.replace(*edit)
    if "devcie" in text:
        text = text.replace("variants: {}", 'variants:\n  v: {source: rice, prompt: "rice."}')
    _params(repo, text)
    try:
        res = dvc(repo, "repro", check=False)
        assert res.returncode != 0 and ran(res) == {"check"}
        lines = [line for line in res.stderr.splitlines() if line.startswith("check: ")]
        assert lines == [f"check: error: params.yaml: {message}"], res.stderr
        assert "Traceback" not in res.stderr + res.stdout
        assert "failed to reproduce 'check'" in res.stderr
        # Nothing else ran, nothing recorded; the committed file is as it was.
        assert (repo / "dvc.lock").read_text() == lock
        assert (repo / "params.checked").read_text() == CHECKED
    finally:
        _params(repo, PARAMS)
    res = dvc(repo, "repro")  # back to the locked params: not even the check runs
    assert ran(res) == set()


def test_an_edit_reruns_the_check_and_only_the_stages_that_read_it(repo: Path) -> None:
    lock = json.dumps(sorted((repo / "dvc.lock").read_text().splitlines()))
    try:
        _params(repo, PARAMS.replace("actors: 1", "actors: 2"))  # no stage lists ray.*
        res = dvc(repo, "repro")
        assert ran(res) == {"check"}
        assert "Stage 'import@rice' didn't change, skipping" in res.stdout
        assert (repo / "params.checked").read_text() == CHECKED
        assert json.loads(dvc(repo, "status", "--json").stdout) == {}
        assert ran(dvc(repo, "repro")) == set()
        _params(repo, PARAMS.replace("actors: 1", "actors: 2").replace("size: 8", "size: 4"))
        assert ran(dvc(repo, "repro")) == {"check", "depth@rice"}  # depth@ reads depth.*
    finally:
        _params(repo, PARAMS)
    res = dvc(repo, "repro")
    assert ran(res) == {"check"}  # depth@rice's earlier output comes from DVC's run-cache
    assert "Stage 'depth@rice' is cached - skipping run" in res.stdout
    assert json.dumps(sorted((repo / "dvc.lock").read_text().splitlines())) == lock


def test_an_alias_bomb_dvc_can_parse_is_refused_by_the_check(repo: Path) -> None:
    """10^5 values: DVC's own parser expands them (seconds) before the check refuses; a file
    expanding to many more grows DVC's memory without bound before any stage runs (the case
    docs/reliability.md names, which `s2 check` refuses in a fraction of a second)."""
    bomb = "a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]\n" for i in range(1, 5)
    )
    _params(repo, PARAMS + bomb)
    try:
        res = dvc(repo, "repro", check=False)
        assert res.returncode != 0 and ran(res) == {"check"}
        assert "its aliases expand to more than 100000 values" in res.stderr
    finally:
        _params(repo, PARAMS)
