"""Edits of params.yaml change only the lines they add or replace, byte for byte.

`s2 variant add` is the one command that edits params.yaml. Each edit here is compared with the
file before it byte for byte: the bytes before the edit and after it are the old ones, and what
lies between is exactly the new entry. The files use every style params.yaml and the docs use:
comments (whole-line and trailing), explicit `null` and `~` (block and flow), flow maps and
lists, block maps, anchors and merge keys, double-, single- and unquoted strings, blank lines;
and each variants layout an edit may meet (flow entries, block entries, a flow map, `{}`,
`variants:` with nothing, `variants: null`, no variants at all), with LF or CRLF line ends and
with or without a final line break: 52 files generated from those.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

from pipeline.config import load_params
from pipeline.config.edit import add_variant
from pipeline.config.yaml_file import load_yaml
from pipeline.errors import ConfigError
from tests.conftest import REPO

HEAD = """\
# Parameters: every style the project's params.yaml and docs use.
models:                 # trailing comment
  dir: weights
  detector: {id: IDEA-Research/grounding-dino-tiny, revision: main}
sources:
  s:
    kind: hdf5
    path: "data/raw/s.hdf5"
    cameras: [robot0_eye_in_hand_image, robot0_agentview_left_image]
    lowdim: null
    filter_key: ~
  b: {kind: bags, path: 'data/raw/b', fps: 10, image_topic: /cam, image_key: cam_image}

depth: {normalize: frame, batch_size: 8}
"""
VARIANTS = {  # the variants section, in each layout (STYLE is the neighbour's prompt quoting)
    "flow_entries": "variants:               # a variant = a source seen through a prompt\n"
    "  rice: {source: s, prompt: STYLE}\n"
    "  cereal: {source: s, prompt: STYLE, cameras: [robot0_eye_in_hand_image]}  # cam\n",
    "block_entries": "variants:\n  rice:\n    source: s\n    prompt: STYLE\n"
    "  # a comment between entries\n  cereal:\n    source: s\n    prompt: STYLE\n"
    "    cameras: [robot0_eye_in_hand_image]\n",
    "flow_map": "variants: {rice: {source: s, prompt: STYLE}}  # one line\n",
    "empty_flow": "variants: {}   # none yet\n",
    "empty_value": "variants:   # none yet\n",
    "null": "variants: null\n",
    "absent": "",
}
STYLES = {"plain": "rice. bowl.", "double": '"rice. bowl."', "single": "'rice. bowl.'"}
TAIL = """\
ray: {enabled: true, address: null, actors: 1}   # null: local
experiments:
  e1:
    variant: rice
    train: &sample
      steps: 100                # 50000
      camera: null
      lowdim: null
      image_size: [40, 40]
    eval: {eval_on: [], eval_windows: null}
  e2:
    variant: rice
    train: {<<: *sample, obs: [rgb], camera: null}
    eval: {}
"""
NEW = {"source": "s", "prompt": "wheat. bowl."}
QUOTED = {"plain": "wheat. bowl.", "double": '"wheat. bowl."', "single": "'wheat. bowl.'"}


def _text(layout: str, style: str, crlf: bool, final_newline: bool) -> str:
    variants = VARIANTS[layout].replace("STYLE", STYLES[style])
    if layout == "absent":  # the last section is not variants (and there are no experiments)
        text = HEAD + "ray: {address: null}\n"
    elif "rice" in variants:
        text = HEAD + variants + TAIL
    else:  # no variant for the experiments to name: variants is the last section
        text = HEAD + variants
    if not final_newline:
        text = text.rstrip("\n")
    return text.replace("\n", "\r\n") if crlf else text


def _is_splice(before: bytes, after: bytes, removed: bytes, added: bytes) -> bool:
    """Whether `after` is `before` with `removed` (at some place) replaced by `added`, every
    other byte as it was."""
    if len(after) != len(before) - len(removed) + len(added):
        return False
    return any(
        before[i : i + len(removed)] == removed
        and after == before[:i] + added + before[i + len(removed) :]
        for i in range(len(before) - len(removed) + 1)
    )


# 7 layouts x 3 quotings of the neighbours x LF / CRLF x with / without a final line break,
# less the quotings of layouts without a neighbour: 52 files.
CASES = [
    c
    for c in itertools.product(VARIANTS, STYLES, [False, True], [True, False])
    if c[1] == "plain" or c[0] in ("flow_entries", "block_entries", "flow_map")
]


@pytest.mark.parametrize(("layout", "style", "crlf", "final"), CASES)
def test_variant_add_changes_only_its_lines(
    tmp_path: Path, layout: str, style: str, crlf: bool, final: bool
) -> None:
    file = tmp_path / "params.yaml"
    before = _text(layout, style, crlf, final).encode()
    file.write_bytes(before)
    old = load_params(file)
    add_variant(file, "wheat", prompt="wheat. bowl.", source="s")
    after = file.read_bytes()
    nl = "\r\n" if crlf else "\n"
    prompt = QUOTED[style]  # as the neighbour before it quotes its prompt
    line = f"  wheat: {{source: s, prompt: {prompt}}}{nl}"
    last = "" if final else nl  # the file's last line gets its line break
    removed, added = {
        "flow_entries": ("", line),
        "block_entries": ("", f"  wheat:{nl}    source: s{nl}    prompt: {prompt}{nl}"),
        "flow_map": ("", f", wheat: {{source: s, prompt: {prompt}}}"),
        "empty_flow": ("", "wheat: {source: s, prompt: wheat. bowl.}"),
        "empty_value": ("", last + line),
        "null": ("null", "{wheat: {source: s, prompt: wheat. bowl.}}"),
        "absent": ("", f"{last}variants:{nl}{line}"),
    }[layout]
    assert _is_splice(before, after, removed.encode(), added.encode()), after.decode()
    if layout in ("flow_entries", "block_entries"):  # after the last entry's line
        at = after.index(added.encode()) + len(added.encode())
        assert after[at:].startswith(b"ray: {enabled")
    # And the values: the old params with one more variant.
    new = load_params(file)
    assert new.variants["wheat"].prompt == "wheat. bowl." and new.variants["wheat"].source == "s"
    assert {k: v for k, v in new.variants.items() if k != "wheat"} == old.variants
    assert (new.sources, new.experiments, new.ray, new.depth) == (
        old.sources,
        old.experiments,
        old.ray,
        old.depth,
    )


def test_the_repository_params_gain_one_line(tmp_path: Path) -> None:
    """The project's own params.yaml (anchors, merge keys, flow maps, `null`s, comments): the
    edit inserts one line in the style of its neighbours and every other byte stays."""
    before = (REPO / "params.yaml").read_bytes()
    file = tmp_path / "params.yaml"
    file.write_bytes(before)
    add_variant(file, "wheat", prompt="wheat. bowl.", from_variant="rice")
    after = file.read_bytes()
    line = b'  wheat: {source: scoop_rice, prompt: "wheat. bowl."}\n'
    assert _is_splice(before, after, b"", line)
    cereal = b'  cereal: {source: scoop_cereal, prompt: "cereal. bowl."}\n'
    assert after.index(line) == after.index(cereal) + len(cereal)


def test_replacing_a_variant_changes_only_its_value(tmp_path: Path) -> None:
    for layout, old_value, new_value in [
        ("flow_entries", b'{source: s, prompt: "rice. bowl."}', b'{source: s, prompt: "rye."}'),
        (
            "block_entries",
            b'source: s\n    prompt: "rice. bowl."',
            b'source: s\n    prompt: "rye."',
        ),
    ]:
        file = tmp_path / f"{layout}.yaml"
        before = _text(layout, "double", False, True).encode()
        file.write_bytes(before)
        add_variant(file, "rice", prompt="rye.", source="s", force=True)
        assert _is_splice(before, file.read_bytes(), old_value, new_value)
        assert load_params(file).variants["rice"].prompt == "rye."
        assert load_params(file).variants["cereal"].cameras == ["robot0_eye_in_hand_image"]


def test_a_prompt_that_needs_quotes_gets_them(tmp_path: Path) -> None:
    file = tmp_path / "params.yaml"
    file.write_text(_text("flow_entries", "plain", False, True))
    for name, prompt in [("a", "it's: x. y."), ("b", "null."), ("c", "#1. {x}."), ("d", "ü. 1.")]:
        add_variant(file, name, prompt=prompt, source="s")
        assert load_params(file).variants[name].prompt == prompt
    assert load_yaml(file, file.read_bytes())["ray"] == {
        "enabled": True,
        "address": None,
        "actors": 1,
    }
    assert file.read_text().count("camera: null") == TAIL.count("camera: null") == 2


def test_an_edit_it_cannot_make_exactly_is_refused_untouched(tmp_path: Path) -> None:
    """A layout the splice does not handle (variants from a merge key) is never written."""
    file = tmp_path / "params.yaml"
    text = (
        "sources:\n  s: {kind: hdf5, path: x.hdf5}\nbase: &v {rice: {source: s, prompt: rice.}}\n"
    )
    file.write_text(text + "variants: *v\n")
    with pytest.raises(ConfigError):  # `base` is no section: refused before any edit
        add_variant(file, "wheat", prompt="wheat.", source="s")
    file.write_text("sources:\n  s: {kind: hdf5, path: x.hdf5}\nvariants: &v {}\n")
    before = file.read_bytes()
    add_variant(file, "wheat", prompt="wheat.", source="s")
    assert file.read_bytes() == before.replace(b"{}", b"{wheat: {source: s, prompt: wheat.}}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params.yaml"]


def test_a_linked_params_file_is_written_through_the_link(tmp_path: Path) -> None:
    real = tmp_path / "config" / "real-params.yaml"
    real.parent.mkdir()
    real.write_bytes((REPO / "params.yaml").read_bytes())
    real.chmod(0o640)
    link = tmp_path / "params.yaml"
    link.symlink_to(os.path.relpath(real, tmp_path))
    add_variant(link, "wheat", prompt="wheat. bowl.", from_variant="rice")
    assert link.is_symlink() and os.readlink(link) == "config/real-params.yaml"
    assert b"  wheat: {source: scoop_rice" in real.read_bytes()
    assert real.stat().st_mode & 0o777 == 0o640
    assert sorted(p.name for p in real.parent.iterdir()) == ["real-params.yaml"]  # no temp file
