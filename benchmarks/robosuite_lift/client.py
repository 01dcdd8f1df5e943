"""The policy side of the robosuite benchmark (in .venv): the simulator as a subprocess in
.venv-robosuite (`sim.py serve`, JSON lines through `protocol`), and the closed loop.

robosuite 1.4 needs numpy 1.x and the trainer numpy 2, so they cannot share a process; one
simulator process steps a batch of episodes, and each policy call takes the latest
observations of every episode still running, as `trainer.sim.rollouts` does. What the policy
sees is made as its dataset was: RGB frames for an RGB policy, otherwise the mask and depth
channels from the simulator's class segmentation and depth through `GroundTruthEncoder` (the
ground-truth stages' own code), with the same camera, size and (upright) flip convention, since
the recorded file and the server both take their frames from `sim.observe`.
"""

from __future__ import annotations

import os
import subprocess
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from benchmarks.robosuite_lift import protocol
from benchmarks.robosuite_lift.sim import APPEARANCES
from pipeline import schema
from pipeline.config import DepthConfig, SegmentConfig, parse_section
from pipeline.errors import S2Error
from pipeline.features.ground_truth import GroundTruthEncoder
from trainer.policy import S2Policy

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "benchmarks/robosuite_lift/sim.py"
ENV_PYTHON = ROOT / ".venv-robosuite/bin/python"
ENV_BUILT = ROOT / ".venv-robosuite/.s2-installed"  # written by the build script when it is done
BUILD = "scripts/robosuite_env.sh"


class SimulatorError(S2Error):
    """The robosuite environment is missing or its process failed."""


def sim_env() -> dict[str, str]:
    """The simulator's process environment: CPU rendering (OSMesa), one thread."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", OMP_NUM_THREADS="1")
    env.update(NUMBA_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    return env


def env_python() -> Path:
    if not ENV_BUILT.exists():
        raise SimulatorError(
            f"{ENV_PYTHON.parent.parent} is missing or unfinished: build the simulator's "
            f"environment with {BUILD} "
            "(robosuite 1.4.0, MuJoCo 2.3.7, OSMesa; a few minutes)"
        )
    return ENV_PYTHON


def record(
    out: Path, appearance: str, demos: int, seed: int, size: int, log: IO[str] | None = None
) -> subprocess.Popen[str]:
    """Start recording `demos` scripted demos (a robomimic image file at `out`); wait() it."""
    if appearance not in APPEARANCES:
        raise SimulatorError(f"unknown appearance {appearance!r} (known: {', '.join(APPEARANCES)})")
    cmd = [str(env_python()), str(SIM), "record", str(out), "--appearance", appearance]
    cmd += ["--demos", str(demos), "--seed", str(seed), "--size", str(size)]
    return subprocess.Popen(
        cmd, env=sim_env(), stdout=subprocess.PIPE, stderr=log or subprocess.DEVNULL, text=True
    )


class Simulator:
    """One `sim.py serve` process: `request` sends one message and returns the reply."""

    def __init__(self, size: int, horizon: int, log: Path | None = None) -> None:
        cmd = [str(env_python()), str(SIM), "serve", "--size", str(size)]
        cmd += ["--horizon", str(horizon)]
        self.log = log
        err = open(log, "a") if log else subprocess.DEVNULL  # noqa: SIM115 (closed in close())
        self.proc = subprocess.Popen(
            cmd, env=sim_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
            text=True, bufsize=1,
        )  # fmt: skip
        self._err = err
        hello = self._receive()
        self.appearances: list[str] = list(hello.get("appearances", []))

    def _receive(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        try:
            reply = protocol.receive(self.proc.stdout)
        except ValueError as exc:  # json's errors are ValueErrors
            raise SimulatorError(f"the robosuite simulator broke the protocol: {exc}") from None
        if reply is None:
            code = self.proc.wait()
            where = f" (its log: {self.log})" if self.log else ""
            raise SimulatorError(f"the robosuite simulator exited with status {code}{where}")
        if "error" in reply:
            raise SimulatorError(f"the robosuite simulator refused a request: {reply['error']}")
        return reply

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        assert self.proc.stdin is not None
        protocol.send(self.proc.stdin, message)
        return self._receive()

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                protocol.send(self.proc.stdin, {"op": "close"})
                self.proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        if hasattr(self._err, "close"):
            self._err.close()

    def __enter__(self) -> Simulator:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class Observer:
    """What the policy sees of a served frame, as its training store held it (RGB (H, W, 3)
    uint8, or (C, H, W) float16 mask / depth channels from the ground truth)."""

    def __init__(self, policy: S2Policy, names: dict[int, str]) -> None:
        data = policy.data
        self.obs = list(data["obs"])
        self.camera = schema.camera_base(str(data["camera"]))
        self.encoder: GroundTruthEncoder | None = None
        if self.obs == ["rgb"]:
            return
        feats = data.get("features") or {}
        depth = parse_section(DepthConfig, feats.get("depth") or {}, "checkpoint: depth")
        seg = parse_section(SegmentConfig, feats.get("segment") or {}, "checkpoint: segment")
        if {depth.method, seg.method} != {"ground_truth"}:
            raise ValueError("the robosuite closed loop runs policies of ground-truth features")
        self.prompt = str(feats.get("prompt"))
        self.encoder = GroundTruthEncoder(names, seg, depth)
        self.channels = [list(schema.CHANNELS).index(c) for c in self.obs]

    def __call__(self, frame: dict[str, np.ndarray]) -> np.ndarray:
        if self.encoder is None:
            return frame[f"{self.camera}_image"]
        seg = frame[schema.segmentation_key(self.camera, "class")][None]
        z = self.encoder.observation(seg, frame[schema.depth_key(self.camera)][None], self.prompt)
        return z[0, self.channels]


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success: bool
    steps: int


def _lowdim(policy: S2Policy, frame: dict[str, np.ndarray]) -> np.ndarray:
    keys = list(policy.data["lowdim"])
    if not keys:
        return np.zeros(0, np.float32)
    return np.concatenate([np.asarray(frame[k], np.float32).ravel() for k in keys])


def rollouts(
    policy: S2Policy,
    sim: Simulator,
    appearance: str,
    seeds: Sequence[int],
    *,
    horizon: int,
    batch: int = 32,
    noise_seed: int = 0,
) -> list[EpisodeResult]:
    """Run `policy` on episodes `seeds` of `appearance` for at most `horizon` steps each,
    stopping an episode at robosuite's `_check_success()`; deterministic for given seeds."""
    policy.reset(noise_seed)
    to = policy.spec.n_obs_steps
    results: list[EpisodeResult] = []
    for start in range(0, len(seeds), batch):
        chunk = list(seeds[start : start + batch])
        reply = sim.request({"op": "reset", "appearance": appearance, "seeds": chunk})
        names = {int(k): str(v) for k, v in reply["classes"].items()}
        observer = Observer(policy, names)
        history: list[deque[tuple[np.ndarray, np.ndarray]]] = []
        for frame in reply["frames"]:
            first = (observer(frame), _lowdim(policy, frame))
            history.append(deque([first] * to, maxlen=to))
        steps, success = [0] * len(chunk), [False] * len(chunk)
        while active := [i for i in range(len(chunk)) if not success[i] and steps[i] < horizon]:
            images = np.stack([np.stack([h[0] for h in history[i]]) for i in active])
            lowdim = np.stack([np.stack([h[1] for h in history[i]]) for i in active])
            actions = policy.predict_batch(images, lowdim)
            for j in range(actions.shape[1]):
                todo = {
                    str(i): actions[k, j].astype(np.float64)
                    for k, i in enumerate(active)
                    if not success[i] and steps[i] < horizon
                }
                if not todo:
                    break
                for key, r in sim.request({"op": "step", "actions": todo})["results"].items():
                    i = int(key)
                    steps[i] += 1
                    success[i] = bool(r["success"])
                    history[i].append((observer(r["frame"]), _lowdim(policy, r["frame"])))
        results += [EpisodeResult(s, ok, n) for s, ok, n in zip(chunk, success, steps, strict=True)]
    return results
