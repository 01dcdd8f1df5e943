"""Bowl-to-bowl scooping as a small numpy simulator: state, dynamics, scripted expert, cameras.

Two bowls stand on a table; one holds a heap of granules. A spoon, driven by end-effector
velocity commands (the actions), must dip into the full bowl, which scoops the granules near
its tip, rise above `CARRY_Z`, move over the empty bowl and lower itself below `POUR_Z`, which
pours them out where it is: into the bowl if it is over one, onto the table if not. The
episode succeeds when most granules (`SUCCESS_FRACTION`) lie in the bowl that was empty, which
the scene decides from its state, never from pictures.

Where the bowls stand, which one is full and where the spoon starts change from episode to
episode and show only in the cameras, so a policy has to look; what the things look like
(`pipeline.samples.instances`) changes from instance to instance and never changes what the
right action is. The scripted expert reads the state and steers the spoon through the task
with a speed of its own per episode, as human demonstrators differ in pace.

One simulator serves every user: the sample recordings (`pipeline.samples.hdf5`, `.bags`)
are the expert's episodes, and `trainer.sim` runs policies in closed loop in it, so recorded
and closed-loop frames agree pixel for pixel. `render` draws each camera's image with its
ground truth (`pipeline.samples.render`): class ids (table, granules, bowl, spoon) and depth.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.samples.instances import INSTANCES, Instance, instance
from pipeline.samples.render import (
    BOWL,
    GRANULES,
    SPOON,
    TABLE,
    CameraSpec,
    Canvas,
    View,
    draw_bowl,
    table_canvas,
    tinted,
)

CAMERAS = ("robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand")
CAMERA_SPECS = {
    "robot0_agentview_left": CameraSpec("robot0_agentview_left", (-0.012, 0.01), 0.60, 0.235),
    "robot0_agentview_right": CameraSpec("robot0_agentview_right", (0.012, 0.01), 0.60, 0.235, 0.9),
    "robot0_eye_in_hand": CameraSpec("robot0_eye_in_hand", (0.0, 0.03), 0.50, 0.25, 1.08),
}
ACTION_DIM = 12  # RoboCasa: 3 pos + 3 rot velocity, gripper, 3 base, torso, base mode
FPS = 20.0
DT = 1.0 / FPS
INSTRUCTIONS = {name: inst.instruction for name, inst in INSTANCES.items()}

# Geometry (metres; the table is z = 0). The same in every instance.
BOWL_INNER, BOWL_OUTER = 0.05, 0.062  # interior and rim radii
RIM_Z = 0.035
FLOOR_Z = (0.008, 0.030)  # interior height at the centre and at the inner radius
GRAIN_LIFT = 0.006  # a grain's top above what it lies on
MOUND = 0.016  # a heap in a bowl is this much higher at the bowl's centre
N_GRAINS = 40
HEAP_RADIUS = 0.026
SPOON_CUP = (0.016, 0.012)  # half-axes of the spoon's cup (x, y)
SPOON_NECK = np.array([0.0, 0.012, 0.002])  # where the handle leaves the cup, from the tip
SPOON_HANDLE = np.array([0.0, 0.11, 0.07])  # handle end relative to the tip
SPOON_CLEARANCE = 0.004  # the tip stays this far above whatever is under it
CUP_PACK = 0.4  # scooped grains sit in the cup at this fraction of their offsets from the tip
POUR_SPREAD = 2.0  # and land at this multiple of their offsets in the cup
WORKSPACE = np.array([[-0.24, -0.16, 0.0], [0.24, 0.20, 0.25]])
MAX_SPEED = 0.5  # m/s per axis: actions are clipped to it

# The task's rules.
SCOOP_Z, SCOOP_RADIUS = 0.045, 0.03  # below SCOOP_Z in a bowl, grains within the radius are taken
CARRY_Z = 0.095  # a loaded spoon lifted above this carries its grains ...
POUR_Z = 0.08  # ... until it is lowered below this, where they pour out
SUCCESS_FRACTION = 0.5  # success: more than this fraction in the bowl that was empty
MAX_STEPS = 120  # closed-loop step limit (the expert needs 45 to 75)

# Where a grain is.
IN_BOWL = (0, 1)
ON_SPOON, ON_TABLE = 2, 3


@dataclass
class State:
    """Everything the scene is: what the dynamics change and the expert reads."""

    bowls: np.ndarray  # (2, 2) bowl centres
    source: int  # the bowl that starts full
    spoon: np.ndarray  # (3,) spoon tip
    grains: np.ndarray  # (N, 2) table position, or offset from the tip when on the spoon
    where: np.ndarray  # (N,) int8: bowl index, ON_SPOON or ON_TABLE
    angles: np.ndarray  # (N,) each grain's orientation (drawing only)
    shades: np.ndarray  # (N,) each grain's colour variation in [-1, 1] (drawing only)
    lifted: bool = False  # carrying: lifted above CARRY_Z since the scoop
    steps: int = 0
    version: int = 0  # increases whenever a grain moves between places (render cache)

    @property
    def target(self) -> int:
        return 1 - self.source

    def in_target(self) -> float:
        """The fraction of grains lying in the bowl that started empty."""
        return float(np.mean(self.where == self.target))


def initial_state(seed: int) -> State:
    """The episode of `seed`: bowl positions, which is full, the heap, the spoon's start.
    Appearance plays no part, so every instance gets the same episode from the same seed."""
    rng = np.random.default_rng(seed)
    bowls = np.array(
        [
            [rng.uniform(-0.16, -0.10), rng.uniform(-0.05, 0.05)],
            [rng.uniform(0.10, 0.16), rng.uniform(-0.05, 0.05)],
        ]
    )
    source = int(rng.integers(2))
    spoon = np.array([rng.uniform(-0.06, 0.06), rng.uniform(0.05, 0.10), rng.uniform(0.14, 0.18)])
    r = HEAP_RADIUS * np.sqrt(rng.uniform(0.0, 1.0, N_GRAINS))
    phi = rng.uniform(0.0, 2 * np.pi, N_GRAINS)
    grains = bowls[source] + np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    where = np.full(N_GRAINS, source, np.int8)
    angles = rng.uniform(0.0, np.pi, N_GRAINS)
    shades = rng.uniform(-1.0, 1.0, N_GRAINS)
    return State(bowls, source, spoon, grains, where, angles, shades)


def surface(state: State, xy: np.ndarray) -> float:
    """Height of what lies under table point xy: a bowl's floor or rim, or the table."""
    for centre in state.bowls:
        r = float(np.hypot(*(xy - centre)))
        if r < BOWL_INNER:
            return FLOOR_Z[0] + (FLOOR_Z[1] - FLOOR_Z[0]) * (r / BOWL_INNER) ** 2
        if r < BOWL_OUTER:
            return RIM_Z
    return 0.0


def grain_height(state: State, i: int) -> float:
    """Height of grain i's top, where it lies: on the spoon, the tip's height; in a bowl, on a
    mound that rises towards the bowl's centre (a heap seen in depth); on the table, flat."""
    where = int(state.where[i])
    if where == ON_SPOON:
        return float(state.spoon[2]) + GRAIN_LIFT
    xy = state.grains[i]
    z = surface(state, xy) + GRAIN_LIFT
    if where in IN_BOWL:
        r = float(np.hypot(*(xy - state.bowls[where])))
        z += MOUND * max(0.0, 1.0 - (r / HEAP_RADIUS) ** 2)
    return z


def step_state(state: State, action: np.ndarray) -> None:
    """Advance one step: move the tip by the commanded velocity, then scoop or pour."""
    v = np.clip(np.asarray(action, np.float64)[:3], -MAX_SPEED, MAX_SPEED)
    p = np.clip(state.spoon + v * DT, WORKSPACE[0], WORKSPACE[1])
    p[2] = max(p[2], surface(state, p[:2]) + SPOON_CLEARANCE)
    state.spoon = p
    state.steps += 1
    on_spoon = state.where == ON_SPOON
    if not state.lifted and p[2] < SCOOP_Z:
        for k in IN_BOWL:
            if np.hypot(*(p[:2] - state.bowls[k])) >= BOWL_INNER:
                continue
            take = (state.where == k) & (np.hypot(*(state.grains - p[:2]).T) < SCOOP_RADIUS)
            if take.any():
                state.grains[take] = (state.grains[take] - p[:2]) * CUP_PACK
                state.where[take] = ON_SPOON
                state.version += 1
    on_spoon = state.where == ON_SPOON
    if on_spoon.any() and p[2] > CARRY_Z:
        state.lifted = True
    if state.lifted and p[2] < POUR_Z:
        land = p[:2] + state.grains[on_spoon] * POUR_SPREAD
        place = np.full(len(land), ON_TABLE, np.int8)
        for k in IN_BOWL:
            place[np.hypot(*(land - state.bowls[k]).T) < BOWL_INNER - 0.004] = k
        state.grains[on_spoon] = land
        state.where[on_spoon] = place
        state.lifted = False
        state.version += 1


# -- the scripted expert ------------------------------------------------------------------------

CRUISE_Z = 0.11  # height of the moves between bowls
SCOOP_DEPTH = 0.016  # how low the expert dips into the heap
POUR_DEPTH = 0.05
GAIN = 10.0  # 1/s: velocity per metre of distance to the next waypoint
TOLERANCE = 0.005  # a waypoint is reached within this distance
HOLD_STEPS = 2  # a demo's steps of standing still after the task


class Expert:
    """Steers the tip through the waypoints of the task, read from the state at the start:
    above the full bowl, into the heap, up, across, down to pour, up. Each episode has its own
    speed (0.28 to 0.38 m/s) and aims within 4 mm of each bowl's centre."""

    def __init__(self, state: State, seed: int) -> None:
        rng = np.random.default_rng([seed, 1])
        self.speed = float(rng.uniform(0.28, 0.38))
        s = state.bowls[state.source] + rng.uniform(-0.004, 0.004, 2)
        t = state.bowls[state.target] + rng.uniform(-0.004, 0.004, 2)
        self.waypoints = [
            np.r_[s, CRUISE_Z],
            np.r_[s, SCOOP_DEPTH],
            np.r_[s, CRUISE_Z],
            np.r_[t, CRUISE_Z],
            np.r_[t, POUR_DEPTH],
            np.r_[t, CRUISE_Z],
        ]
        self.next = 0

    @property
    def done(self) -> bool:
        return self.next >= len(self.waypoints)

    def __call__(self, state: State) -> np.ndarray:
        while not self.done and np.linalg.norm(self.waypoints[self.next] - state.spoon) < TOLERANCE:
            self.next += 1
        v = np.zeros(3)
        if not self.done:
            v = (self.waypoints[self.next] - state.spoon) * GAIN
            norm = float(np.linalg.norm(v))
            if norm > self.speed:
                v *= self.speed / norm
        return make_action(v)


def make_action(velocity: np.ndarray) -> np.ndarray:
    """The 12-D RoboCasa action of a tip velocity: rotation and base still, gripper closed on
    the spoon, base mode 'arm'."""
    action = np.zeros(ACTION_DIM, np.float32)
    action[:3] = velocity
    action[6] = -1.0
    action[11] = -1.0
    return action


# -- cameras -------------------------------------------------------------------------------------


def class_names(instance_name: str) -> dict[int, str]:
    """Segmentation id -> class name; the granules are named as the instance calls them."""
    granule = instance(instance_name).granule.name
    return {TABLE: "table", GRANULES: granule, BOWL: "bowl", SPOON: "spoon"}


@dataclass(frozen=True)
class Frame:
    """What the cameras see at one step, per camera: (H, W, 3) uint8 RGB, upright; class ids
    (H, W) int32 (`render.TABLE`, `GRANULES`, `BOWL`, `SPOON`); depth (H, W) float32 metres."""

    images: dict[str, np.ndarray]
    segmentation: dict[str, np.ndarray]
    depth: dict[str, np.ndarray]


class Renderer:
    """Draws one episode's state for a set of cameras. The table and bowls are drawn once per
    episode; the grains again only when one moves between places; the spoon every step."""

    def __init__(self, inst: Instance, state: State, cameras: Sequence[str], size: int) -> None:
        self.instance, self.state = inst, state
        self.views = [View(CAMERA_SPECS[c], size) for c in cameras]
        self.static = [self._static(v) for v in self.views]
        self.layers: list[Canvas] = []
        self.version = -1
        g = inst.granule
        base = np.asarray(g.colour, np.float32)
        self.grain_colours = [
            np.stack([tinted(base * (1 + g.jitter * s), v.spec.tint) for s in state.shades])
            for v in self.views
        ]

    def _static(self, view: View) -> Canvas:
        canvas = table_canvas(self.instance, view)
        for centre in self.state.bowls:
            draw_bowl(
                canvas, view, self.instance.bowl, centre, (BOWL_INNER, BOWL_OUTER), RIM_Z, FLOOR_Z
            )
        return canvas

    def _grains(
        self, canvas: Canvas, k: int, idx: np.ndarray, xy: np.ndarray, z: np.ndarray
    ) -> None:
        g, st = self.instance.granule, self.state
        self.views[k].ellipses(
            canvas,
            xy,
            z,
            g.size,
            st.angles[idx],
            self.grain_colours[k][idx],
            GRANULES,
            hole=0.45 if g.shape == "ring" else 0.0,
            crease=0.45 if g.shape == "crease" else 0.0,
        )

    def _layer(self, k: int) -> Canvas:
        """Table, bowls and every grain not on the spoon, drawn place by place."""
        canvas = self.static[k].copy()
        st = self.state
        for place in (*IN_BOWL, ON_TABLE):
            idx = np.flatnonzero(st.where == place)
            z = np.array([grain_height(st, int(i)) for i in idx])
            self._grains(canvas, k, idx, st.grains[idx], z)
        return canvas

    def render(self) -> list[Canvas]:
        st = self.state
        if st.version != self.version:
            self.layers = [self._layer(k) for k in range(len(self.views))]
            self.version = st.version
        out = []
        tip = st.spoon
        metal = np.array([186, 188, 196], np.float32)
        for k, view in enumerate(self.views):
            canvas = self.layers[k].copy()
            tint = view.spec.tint
            handle = tinted(metal * 0.9, tint)
            view.capsule(canvas, tip + SPOON_NECK, tip + SPOON_HANDLE, 0.0045, handle, SPOON)
            view.ellipse(canvas, tip[:2], float(tip[2]), SPOON_CUP, 0.0, tinted(metal, tint), SPOON)
            idx = np.flatnonzero(st.where == ON_SPOON)
            z = np.full(len(idx), float(tip[2]) + GRAIN_LIFT)
            self._grains(canvas, k, idx, tip[:2] + st.grains[idx], z)
            out.append(canvas)
        return out


class Scene:
    """One episode of one instance: `step(action)`, `render()`, `success`, `expert_action()`."""

    def __init__(
        self, instance_name: str, seed: int, cameras: Sequence[str] = CAMERAS, size: int = 128
    ) -> None:
        unknown = [c for c in cameras if c not in CAMERA_SPECS]
        if unknown:
            raise ValueError(f"unknown camera {unknown[0]!r} (known: {', '.join(CAMERAS)})")
        self.instance = instance(instance_name)
        self.seed = seed
        self.cameras = list(cameras)
        self.state = initial_state(seed)
        self.expert = Expert(self.state, seed)
        self.renderer = Renderer(self.instance, self.state, self.cameras, size)

    @property
    def class_names(self) -> dict[int, str]:
        return class_names(self.instance.name)

    @property
    def success(self) -> bool:
        return self.state.in_target() > SUCCESS_FRACTION

    def step(self, action: np.ndarray) -> None:
        step_state(self.state, action)

    def expert_action(self) -> np.ndarray:
        return self.expert(self.state)

    def render(self) -> Frame:
        canvases = self.renderer.render()
        return Frame(
            {c: v.rgb for c, v in zip(self.cameras, canvases, strict=True)},
            {c: v.seg for c, v in zip(self.cameras, canvases, strict=True)},
            {c: v.depth for c, v in zip(self.cameras, canvases, strict=True)},
        )

    def proprioception(self) -> dict[str, np.ndarray]:
        """The low-dim observations a recording keeps (RoboCasa's key names)."""
        return {
            "robot0_eef_pos": self.state.spoon.astype(np.float32),
            "robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0], np.float32),
            "robot0_gripper_qpos": np.array([0.02, -0.02], np.float32),
        }


@dataclass(frozen=True)
class Step:
    """One recorded time step: what the cameras saw, proprioception, and the action taken."""

    frame: Frame
    eef_pos: np.ndarray  # (3,) spoon tip position, metres
    eef_quat: np.ndarray  # (4,) xyzw
    gripper_qpos: np.ndarray  # (2,)
    action: np.ndarray  # (12,)

    @property
    def images(self) -> dict[str, np.ndarray]:
        return self.frame.images


def scoop_episode(
    instance_name: str,
    n: int | None,
    seed: int,
    size: int = 128,
    cameras: Sequence[str] = CAMERAS,
) -> Iterator[Step]:
    """The expert's episode `seed` of `instance_name`: `n` steps (None: until the task is done,
    plus HOLD_STEPS standing still; a longer n stands still for the rest, a shorter one stops
    early)."""
    scene = Scene(instance_name, seed, cameras, size)
    t, hold = 0, 0
    while (n is None and hold < HOLD_STEPS) or (n is not None and t < n):
        frame = scene.render()
        action = scene.expert_action()
        prop = scene.proprioception()
        yield Step(
            frame=frame,
            eef_pos=prop["robot0_eef_pos"],
            eef_quat=prop["robot0_eef_quat"],
            gripper_qpos=prop["robot0_gripper_qpos"],
            action=action,
        )
        scene.step(action)
        t += 1
        if scene.expert.done:
            hold += 1
