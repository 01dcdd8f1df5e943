"""The simulator side of the robosuite benchmark: runs in .venv-robosuite (robosuite 1.4.0,
MuJoCo 2.3.7, numpy 1.26; built by scripts/robosuite_env.sh), never imports the project's
torch stack, and talks to it only through files and `protocol` (JSON lines).

    .venv-robosuite/bin/python benchmarks/robosuite_lift/sim.py record OUT.hdf5
        --appearance redwood --demos 100 --seed 0 [--size 84]
    .venv-robosuite/bin/python benchmarks/robosuite_lift/sim.py serve [--size 84 --horizon 100]

Task: robosuite's Lift, Panda arm, OSC_POSE controller, 20 Hz; success is robosuite's own
`env._check_success()` (the cube more than 4 cm above the table).

Appearance instances (`APPEARANCES`) change how the cube or the table looks and nothing else:
a `Lift` subclass builds the cube in its `_load_model` with another material (robosuite reloads
the XML on every reset, so a change made anywhere else is silently lost), with the size range,
placement sampler and random draws of robosuite's own Lift, so seed s is the same episode in
every appearance.

Frames: the agentview camera at `--size` px, RGB, depth (metres from the camera, converted from
MuJoCo's normalised z-buffer by robosuite's `get_real_depth_map`) and class segmentation.
Image convention: the frames are kept UPRIGHT (row 0 is the top of the picture; robosuite's
`macros.IMAGE_CONVENTION = "opencv"`), the convention robomimic's extracted datasets keep.
MuJoCo renders bottom-up, so robosuite's default ("opengl") frames are upside down. Recording
and the closed loop both get their frames from `observe`, so a policy sees in closed loop
exactly the pixels of its training file.

`record` writes robomimic's image-dataset layout, as robosuite's collector + robomimic's
`dataset_states_to_obs.py` do: `data.attrs["env_args"]` (JSON: env_name, type 1, env_version,
env_kwargs with the segmentation class names), `data/demo_N/{actions, states, rewards, dones,
obs/<key>}` with the `model_file` (MuJoCo XML) and `num_samples` attrs, `mask/train|valid`.
The scripted expert (`Expert`): 10 cm above the cube, down to it, close for 10 steps, lift;
demos that fail are not kept (robomimic keeps successful demos), their seeds are listed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, cast

if not __package__:  # run as a script (in .venv-robosuite): the repository's modules
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from benchmarks.robosuite_lift import protocol

CAMERA = "agentview"
PROPRIO = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
# Class names as the prompt says them; robosuite's class segmentation labels geoms by model
# class (id 0: anything of no model, the table and floor; then the models' classes + 1).
CLASS_NAMES = {
    "BoxObject": "cube",
    "Panda": "robot",
    "PandaGripper": "gripper",
    "RethinkMount": "mount",
}
# name -> what changes: the cube's texture (a robosuite texture) or flat colour, the table's.
APPEARANCES: dict[str, dict[str, Any]] = {
    "redwood": {"cube_texture": "WoodRed"},  # robosuite's own Lift cube: the training one
    "greenwood": {"cube_texture": "WoodGreen"},
    "blue": {"cube_rgba": [0.15, 0.3, 0.95, 1.0]},
    "yellow": {"cube_rgba": [0.95, 0.85, 0.1, 1.0]},
    "dark_table": {"cube_texture": "WoodRed", "table_rgba": [0.22, 0.13, 0.08, 1.0]},
}
MAX_DEMO_STEPS = 150


def _lift_class() -> Any:
    from robosuite.environments.manipulation.lift import Lift
    from robosuite.environments.manipulation.single_arm_env import SingleArmEnv
    from robosuite.models.arenas import TableArena
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.mjcf_utils import CustomMaterial, array_to_string
    from robosuite.utils.placement_samplers import UniformRandomSampler

    class AppearanceLift(Lift):
        """Lift whose cube (and table) look as `APPEARANCES[appearance]` says."""

        def __init__(self, appearance: str = "redwood", **kwargs: Any) -> None:
            self.appearance = APPEARANCES[appearance]
            super().__init__(**kwargs)

        def _load_model(self) -> None:
            # Lift._load_model, line for line, but the cube's material and the table's colour.
            SingleArmEnv._load_model(self)
            xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
            self.robots[0].robot_model.set_base_xpos(xpos)
            arena = TableArena(
                table_full_size=self.table_full_size,
                table_friction=self.table_friction,
                table_offset=self.table_offset,
            )
            arena.set_origin([0, 0, 0])
            look = self.appearance
            if "table_rgba" in look:
                arena.table_visual.attrib.pop("material", None)
                arena.table_visual.set("rgba", array_to_string(look["table_rgba"]))
            material = None
            if "cube_texture" in look:
                material = CustomMaterial(
                    texture=look["cube_texture"],
                    tex_name="cubetex",
                    mat_name="cube_mat",
                    tex_attrib={"type": "cube"},
                    mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"},
                )
            self.cube = BoxObject(
                name="cube",
                size_min=[0.020, 0.020, 0.020],
                size_max=[0.022, 0.022, 0.022],
                rgba=look.get("cube_rgba", [1, 0, 0, 1]),
                material=material,
            )
            sampler = cast(Any, self).placement_initializer
            if sampler is not None:
                sampler.reset()
                sampler.add_objects(self.cube)
            else:
                self.placement_initializer = UniformRandomSampler(
                    name="ObjectSampler",
                    mujoco_objects=self.cube,
                    x_range=[-0.03, 0.03],
                    y_range=[-0.03, 0.03],
                    rotation=None,
                    ensure_object_boundary_in_range=False,
                    ensure_valid_placement=True,
                    reference_pos=self.table_offset,
                    z_offset=0.01,
                )
            self.model = ManipulationTask(
                mujoco_arena=arena,
                mujoco_robots=[robot.robot_model for robot in self.robots],
                mujoco_objects=self.cube,
            )

    return AppearanceLift


def env_kwargs(size: int, horizon: int) -> dict[str, Any]:
    """robosuite.make's keyword arguments (what `env_args["env_kwargs"]` records)."""
    from robosuite.controllers import load_controller_config

    return {
        "robots": ["Panda"],
        "controller_configs": load_controller_config(default_controller="OSC_POSE"),
        "has_renderer": False,
        "has_offscreen_renderer": True,
        "ignore_done": True,
        "use_object_obs": True,
        "use_camera_obs": True,
        "control_freq": 20,
        "horizon": horizon,
        "reward_shaping": False,
        "camera_names": [CAMERA],
        "camera_heights": size,
        "camera_widths": size,
        "camera_depths": True,
        "camera_segmentations": "class",
    }


def make_env(appearance: str, size: int, horizon: int) -> Any:
    from robosuite import macros

    macros.IMAGE_CONVENTION = "opencv"  # upright frames (read when the cameras are set up)
    return _lift_class()(appearance=appearance, **env_kwargs(size, horizon))


def class_names(env: Any) -> dict[int, str]:
    """Class segmentation id -> name, as robosuite numbers them (`_create_segementation_sensor`:
    the model's classes in order, + 1; 0 for geoms of no model)."""
    names = {0: "background"}
    for i, cls in enumerate(env.model.classes_to_ids.keys()):
        names[i + 1] = CLASS_NAMES.get(cls, cls)
    return names


def reset(env: Any, seed: int) -> dict[str, Any]:
    """Episode `seed`: robosuite draws the cube's size and place and the arm's joint noise from
    numpy's global generator, so seeding it makes the episode."""
    np.random.seed(seed)
    return env.reset()


def observe(env: Any, obs: dict[str, Any]) -> dict[str, np.ndarray]:
    """The recorded / served observation of a robosuite observation dict: the camera's RGB
    (H, W, 3) uint8, depth (H, W, 1) float32 metres, class ids (H, W, 1) int32, proprioception
    and the object state (float64)."""
    from robosuite.utils.camera_utils import get_real_depth_map

    depth = np.clip(np.asarray(obs[f"{CAMERA}_depth"], np.float64), 0.0, 1.0)
    out = {
        f"{CAMERA}_image": np.ascontiguousarray(obs[f"{CAMERA}_image"], np.uint8),
        f"{CAMERA}_depth": get_real_depth_map(env.sim, depth).astype(np.float32),
        f"{CAMERA}_segmentation_class": np.asarray(obs[f"{CAMERA}_segmentation_class"], np.int32),
    }
    for key in PROPRIO:
        out[key] = np.asarray(obs[key], np.float64)
    out["object"] = np.asarray(obs["object-state"], np.float64)
    return out


class Expert:
    """The scripted grasp: 10 cm above the cube, down to it, close for 10 steps, lift 20 cm.
    OSC_POSE deltas (1 = 5 cm per step), no rotation; gripper -1 open, +1 closed."""

    def __init__(self) -> None:
        self.phase, self.closed, self.lift_from = 0, 0, np.zeros(3)

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        eef, cube = np.asarray(obs["robot0_eef_pos"]), np.asarray(obs["cube_pos"])
        grip = -1.0
        if self.phase == 0:
            target = cube + np.array([0, 0, 0.10])
            if np.linalg.norm(target - eef) < 0.01:
                self.phase = 1
        if self.phase == 1:
            target = cube + np.array([0, 0, -0.005])
            if np.linalg.norm(target - eef) < 0.008:
                self.phase, self.lift_from = 2, eef.copy()
        if self.phase == 2:
            target, grip = self.lift_from, 1.0
            self.closed += 1
            if self.closed >= 10:
                self.phase = 3
        if self.phase == 3:
            target, grip = self.lift_from + np.array([0, 0, 0.2]), 1.0
        action = np.zeros(7)
        action[:3] = np.clip(10.0 * (target - eef), -1.0, 1.0)
        action[6] = grip
        return action


def env_args(env: Any, appearance: str, size: int, horizon: int) -> dict[str, Any]:
    import robosuite

    kwargs = env_kwargs(size, horizon)
    kwargs.update(
        appearance=appearance,
        appearance_spec=APPEARANCES[appearance],
        image_convention="opencv (upright: row 0 is the top)",
        camera_depth_units="m",
        segmentation_classes={"class": {str(k): v for k, v in class_names(env).items()}},
    )
    return {
        "env_name": "Lift",
        "env_class": "benchmarks/robosuite_lift/sim.py AppearanceLift",
        "type": 1,
        "env_version": robosuite.__version__,
        "env_kwargs": kwargs,
    }


def record(out: Path, appearance: str, demos: int, seed: int, size: int) -> dict[str, Any]:
    """`demos` successful scripted demos of episodes seed*1000, seed*1000+1, ... written to
    `out` (via a temporary sibling, renamed at the end); returns what was done."""
    import h5py

    env = make_env(appearance, size, MAX_DEMO_STEPS)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    kept: list[int] = []
    failed: list[int] = []
    total = 0
    gz = {"compression": "gzip", "compression_opts": 1}
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        episode = seed * 1000
        while len(kept) < demos:
            if episode - seed * 1000 >= 2 * demos + 10:
                raise SystemExit(f"sim: error: the expert failed {len(failed)} episodes")
            obs, expert = reset(env, episode), Expert()
            xml = env.sim.model.get_xml()
            rows: list[dict[str, np.ndarray]] = []
            states, actions = [], []
            for _ in range(MAX_DEMO_STEPS):
                rows.append(observe(env, obs))
                states.append(np.asarray(env.sim.get_state().flatten()))
                actions.append(expert(obs))
                obs, _, _, _ = env.step(actions[-1])
                if env._check_success():
                    break
            if not env._check_success():
                failed.append(episode)
                episode += 1
                continue
            demo = data.create_group(f"demo_{len(kept) + 1}")
            n = len(rows)
            demo.attrs.update(num_samples=n, model_file=xml, episode_seed=episode)
            for key in rows[0]:
                value = np.stack([r[key] for r in rows])
                opts = {**gz, "chunks": (1, *value.shape[1:])} if value.ndim == 4 else {}
                demo.create_dataset(f"obs/{key}", data=value, **opts)
            demo.create_dataset("actions", data=np.stack(actions))
            demo.create_dataset("states", data=np.stack(states))
            demo.create_dataset("rewards", data=np.r_[np.zeros(n - 1), 1.0])
            demo.create_dataset("dones", data=np.r_[np.zeros(n - 1), 1].astype(np.int64))
            kept.append(episode)
            total += n
            episode += 1
        data.attrs["env_args"] = json.dumps(env_args(env, appearance, size, MAX_DEMO_STEPS))
        data.attrs["total"] = total
        names = [f"demo_{i + 1}" for i in range(len(kept))]
        n_valid = max(1, len(names) // 10) if len(names) > 1 else 0
        f.create_dataset("mask/train", data=np.array(names[: len(names) - n_valid], dtype="S"))
        f.create_dataset("mask/valid", data=np.array(names[len(names) - n_valid :], dtype="S"))
    env.close()
    tmp.replace(out)
    return {"demos": kept, "failed": failed, "frames": total}


class Server:
    """A batch of episodes of one appearance, stepped on request (`serve`)."""

    def __init__(self, size: int, horizon: int) -> None:
        self.size, self.horizon = size, horizon
        self.appearance: str | None = None
        self.envs: list[Any] = []
        self.steps: list[int] = []

    def reset(self, appearance: str, seeds: list[int]) -> dict[str, Any]:
        if appearance != self.appearance or len(seeds) > len(self.envs):
            for env in self.envs:
                env.close()
            self.envs = [make_env(appearance, self.size, self.horizon) for _ in seeds]
            self.appearance = appearance
        frames = [observe(env, reset(env, s)) for env, s in zip(self.envs, seeds, strict=False)]
        self.steps = [0] * len(seeds)
        return {"frames": frames, "classes": class_names(self.envs[0])}

    def step(self, actions: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, action in actions.items():
            i = int(key)
            env = self.envs[i]
            obs, _, _, _ = env.step(np.asarray(action, np.float64))
            self.steps[i] += 1
            out[key] = {"frame": observe(env, obs), "success": bool(env._check_success())}
        return {"results": out}

    def handle(self, msg: dict[str, Any]) -> dict[str, Any]:
        op = msg.get("op")
        if op == "reset":
            return self.reset(str(msg["appearance"]), [int(s) for s in msg["seeds"]])
        if op == "step":
            return self.step(dict(msg["actions"]))
        if op == "render_state":  # one recorded state, rendered as the closed loop does
            if not self.envs:
                raise ValueError("render_state needs a reset first")
            env = self.envs[0]
            env.sim.set_state_from_flattened(np.asarray(msg["state"], np.float64))
            env.sim.forward()
            frame = observe(env, env._get_observations(force_update=True))
            # MuJoCo's own picture of the camera, bottom-up: what the flip convention flips.
            raw = env.sim.render(camera_name=CAMERA, width=self.size, height=self.size)
            return {"frame": frame, "raw_image": np.ascontiguousarray(raw, np.uint8)}
        raise ValueError(f"unknown op {op!r}")


def serve(size: int, horizon: int) -> int:
    # The protocol owns the real stdout; whatever else writes there (robosuite prints notices
    # when its modules load, C libraries may too) goes to stderr, the client's log.
    wire = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    server = Server(size, horizon)
    protocol.send(wire, {"ready": True, "appearances": list(APPEARANCES)})
    while (msg := protocol.receive(sys.stdin)) is not None:
        if msg.get("op") == "close":
            break
        try:
            protocol.send(wire, server.handle(msg))
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            protocol.send(wire, {"error": f"{type(exc).__name__}: {exc}"})
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record", help="scripted demos -> a robomimic image HDF5 file")
    rec.add_argument("out", type=Path)
    rec.add_argument("--appearance", choices=list(APPEARANCES), default="redwood")
    rec.add_argument("--demos", type=int, default=10)
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--size", type=int, default=84)
    srv = sub.add_parser("serve", help="closed loop: JSON lines on stdin / stdout")
    srv.add_argument("--size", type=int, default=84)
    srv.add_argument("--horizon", type=int, default=100)
    args = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "osmesa")  # CPU rendering
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    if args.cmd == "record":
        wire = os.fdopen(os.dup(1), "w")
        os.dup2(2, 1)
        sys.stdout = sys.stderr
        done = record(args.out, args.appearance, args.demos, args.seed, args.size)
        wire.write(json.dumps(done) + "\n")
        wire.close()
        return 0
    return serve(args.size, args.horizon)


if __name__ == "__main__":
    sys.exit(main())
