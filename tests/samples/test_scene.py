"""The scooping simulator: determinism, the expert's success on every instance, the task's
rules, and ground truth that is exactly the rendered objects' pixels."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.samples import instances, render, scene
from pipeline.samples.instances import INSTANCES, TRAINING_INSTANCES, UNSEEN_INSTANCES

CAM = "robot0_agentview_left"


def _expert_run(name: str, seed: int, size: int = 48) -> list[scene.Step]:
    return list(scene.scoop_episode(name, None, seed, size, scene.CAMERAS))


def test_instances_are_named_sets_and_differ_only_in_appearance() -> None:
    assert set(TRAINING_INSTANCES).isdisjoint(UNSEEN_INSTANCES)
    assert set(TRAINING_INSTANCES) | set(UNSEEN_INSTANCES) == set(INSTANCES)
    names = {i.granule.name for i in INSTANCES.values()}
    assert {"rice", "cereal", "lentils", "beans", "coffee beans"} <= names
    assert len({i.bowl for i in INSTANCES.values()}) == len(INSTANCES)
    assert len({i.table for i in INSTANCES.values()}) == len(INSTANCES)
    with pytest.raises(ValueError, match="unknown instance 'quinoa'"):
        instances.instance("quinoa")


def test_deterministic_per_seed_and_instance_changes_only_pixels() -> None:
    a, b = _expert_run("rice", 7), _expert_run("rice", 7)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.action, y.action)
        for cam in scene.CAMERAS:
            np.testing.assert_array_equal(x.frame.images[cam], y.frame.images[cam])
            np.testing.assert_array_equal(x.frame.segmentation[cam], y.frame.segmentation[cam])
            np.testing.assert_array_equal(x.frame.depth[cam], y.frame.depth[cam])
    other = _expert_run("rice", 8)
    assert not np.array_equal(a[0].frame.images[CAM], other[0].frame.images[CAM])
    # Another instance: the same episode (motion, ground truth of everything but the grains'
    # drawn shapes), other pictures.
    c = _expert_run("lentils", 7)
    np.testing.assert_array_equal(np.stack([s.action for s in a]), np.stack([s.action for s in c]))
    np.testing.assert_array_equal(
        np.stack([s.eef_pos for s in a]), np.stack([s.eef_pos for s in c])
    )
    assert (a[0].frame.images[CAM] != c[0].frame.images[CAM]).mean() > 0.5
    spoon = [s.frame.segmentation[CAM] == render.SPOON for s in (a[10], c[10])]
    np.testing.assert_array_equal(*spoon)


@pytest.mark.parametrize("name", list(INSTANCES))
@pytest.mark.slow
def test_scripted_expert_succeeds_on_every_instance(name: str) -> None:
    """The expert reads the state; rendering (done here too, small) must not change it."""
    wins, lengths = 0, []
    for seed in range(60):
        s = scene.Scene(name, 1000 + seed, [CAM], 32)
        while not s.success and s.state.steps < scene.MAX_STEPS:
            s.render()
            s.step(s.expert_action())
        wins += s.success
        lengths.append(s.state.steps)
    assert wins / 60 >= 0.95
    assert max(lengths) < scene.MAX_STEPS


def test_the_task_needs_the_bowls_positions() -> None:
    """Aiming at where the bowls stand on average, knowing which one is full, mostly fails:
    what a policy that does not look at the bowls could do at best."""
    wins = 0
    for seed in range(60):
        s = scene.Scene("rice", seed, [CAM], 32)
        mean = np.array([[-0.13, 0.0], [0.13, 0.0]])
        src, dst = mean[s.state.source], mean[s.state.target]
        s.expert.waypoints = [
            np.r_[src, scene.CRUISE_Z],
            np.r_[src, scene.SCOOP_DEPTH],
            np.r_[src, scene.CRUISE_Z],
            np.r_[dst, scene.CRUISE_Z],
            np.r_[dst, scene.POUR_DEPTH],
            np.r_[dst, scene.CRUISE_Z],
        ]
        while not s.success and s.state.steps < scene.MAX_STEPS:
            s.step(s.expert_action())
        wins += s.success
    assert wins / 60 < 0.4


def test_scoop_carry_pour_rules() -> None:
    s = scene.Scene("rice", 3, [CAM], 32)
    st = s.state
    full, empty = st.bowls[st.source], st.bowls[st.target]

    def move_to(p: np.ndarray) -> None:
        for _ in range(200):
            d = p - st.spoon
            if np.linalg.norm(d) < 1e-3:
                return
            s.step(scene.make_action(np.clip(d * scene.FPS, -0.3, 0.3)))

    move_to(np.r_[full, 0.11])
    move_to(np.r_[full, 0.015])
    assert (st.where == scene.ON_SPOON).sum() == scene.N_GRAINS  # the whole heap
    move_to(np.r_[full, 0.06])
    assert not st.lifted and (st.where == scene.ON_SPOON).all()  # not yet carried: no pour
    move_to(np.r_[full, 0.11])
    assert st.lifted
    move_to(np.r_[0.0, 0.15, 0.11])  # over the table, between the bowls
    move_to(np.r_[0.0, 0.15, 0.05])  # lowered: poured onto the table
    assert (st.where == scene.ON_TABLE).all() and not s.success
    # The tip never goes through what is under it.
    move_to(np.r_[empty, -0.05])
    assert st.spoon[2] == pytest.approx(scene.FLOOR_Z[0] + scene.SPOON_CLEARANCE, abs=2e-3)


def test_pouring_into_the_empty_bowl_succeeds() -> None:
    s = scene.Scene("beans", 5, [CAM], 32)
    for _ in range(scene.MAX_STEPS):
        s.step(s.expert_action())
        if s.success:
            break
    assert s.success and s.state.in_target() > scene.SUCCESS_FRACTION
    assert 30 <= s.state.steps <= 80


FLAT = instances.Instance(
    "flat",
    instances.Granule("grain", (250, 0, 0), instances.RICE.size, jitter=0.0),
    instances.Bowl((0, 250, 0), (0, 250, 0)),
    instances.Table("flat", (0, 0, 250)),
)


def test_ground_truth_masks_are_the_rendered_objects_pixels(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With every class drawn in a colour of its own (blue table, red grains, green bowls
    (shaded), grey spoon), each pixel's colour says what was drawn there; the segmentation
    must say the same, pixel for pixel, in every frame."""
    monkeypatch.setitem(INSTANCES, "flat", FLAT)
    spec = scene.CAMERA_SPECS[CAM]
    checked = 0
    for step in scene.scoop_episode("flat", None, 11, 64, [CAM]):
        rgb, seg, depth = (
            step.frame.images[CAM],
            step.frame.segmentation[CAM],
            step.frame.depth[CAM],
        )
        assert seg.dtype == render.SEGMENTATION_DTYPE and depth.dtype == np.float32
        grey = np.ptp(rgb.astype(int), axis=-1) < 20
        drawn = np.where(grey, render.SPOON, np.choose(np.argmax(rgb, axis=-1), [1, 2, 0]))
        np.testing.assert_array_equal(seg, drawn)
        spoon_colours = {(186, 188, 196), (167, 169, 176)}  # the cup, the handle
        assert {tuple(c) for c in rgb[seg == render.SPOON]} <= spoon_colours
        # Depth: the table at the camera's height; everything else nearer.
        np.testing.assert_array_equal(depth[seg == render.TABLE], np.float32(spec.height))
        assert (depth[seg != render.TABLE] < spec.height).all()
        # The spoon from its tip up to its handle's end (the cup may hide under grains).
        tip, top = step.eef_pos[2], step.eef_pos[2] + scene.SPOON_HANDLE[2]
        spoon = depth[seg == render.SPOON]
        assert spec.height - top - 1e-4 <= spoon.min() and spoon.max() <= spec.height - tip + 1e-4
        checked += 1
    assert checked > 40
    # A real instance's grains are where the flat one's are: shapes and places do not depend
    # on the colours.
    a = next(iter(scene.scoop_episode("flat", 1, 11, 64, [CAM])))
    b = next(iter(scene.scoop_episode("rice", 1, 11, 64, [CAM])))
    np.testing.assert_array_equal(a.frame.segmentation[CAM], b.frame.segmentation[CAM])
    np.testing.assert_array_equal(a.frame.depth[CAM], b.frame.depth[CAM])


def test_every_class_is_seen_and_the_heap_moves() -> None:
    steps = _expert_run("cereal", 2, 64)
    first, last = steps[0].frame.segmentation[CAM], steps[-1].frame.segmentation[CAM]
    assert set(np.unique(first)) == {render.TABLE, render.GRANULES, render.BOWL, render.SPOON}
    st = scene.initial_state(2)
    view = render.View(scene.CAMERA_SPECS[CAM], 64)

    def grains_in(seg: np.ndarray, bowl: int) -> int:
        c = view.project(st.bowls[bowl], scene.RIM_Z)
        r = scene.BOWL_INNER * view.scale(scene.RIM_Z)
        disc = (view.xs - c[0]) ** 2 + (view.ys - c[1]) ** 2 < r * r
        return int((disc & (seg == render.GRANULES)).sum())

    assert grains_in(first, st.source) > 20 and grains_in(first, st.target) == 0
    assert grains_in(last, st.source) == 0 and grains_in(last, st.target) > 20
    assert scene.class_names("coffee") == {0: "table", 1: "coffee beans", 2: "bowl", 3: "spoon"}


def test_unknown_camera_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown camera 'front'"):
        scene.Scene("rice", 0, ["front"], 32)
    assert dataclasses.is_dataclass(scene.State)
