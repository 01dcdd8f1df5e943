"""The closed-loop scoop task: a trained policy acting in the sample scene's simulator.

`ScoopEnv` is one episode at a time of `pipeline.samples.scene` (the simulator the sample
recordings come from, so a policy sees in closed loop the very pixels it was trained on):
`reset(seed, instance)`, `step(action)`, `render()` (camera images with their ground-truth
segmentation and depth), `success` (decided from the scene's state: most granules in the bowl
that started empty) and `done` (success, or `max_steps`).

`rollouts` runs a policy over many episodes at once. Each policy call takes the latest
observations of every episode still running as one batch, so a 50-episode evaluation costs
about as many network calls as one episode; each episode then executes its `n_action_steps`
actions, stopping early on success. Observations are made exactly as the training data was:
RGB frames for an RGB policy; otherwise the mask and depth channels from the scene's ground
truth through `pipeline.features.ground_truth.GroundTruthEncoder` (the ground-truth stages'
own code), or for a policy trained on model-built features, its models on the rendered frames,
with the prompt naming this instance's granules, quantised as the stores keep them.
Results are deterministic for a given policy, seeds and instance.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from pipeline import schema
from pipeline.config import DepthConfig, SegmentConfig, parse_section
from pipeline.features.ground_truth import GroundTruthEncoder
from pipeline.prompt import Prompt
from pipeline.samples import scene
from trainer.policy import S2Policy


class ScoopEnv:
    """The scooping task in closed loop, seen by the cameras `cameras` at `size` pixels."""

    def __init__(
        self,
        cameras: Sequence[str] = scene.CAMERAS,
        size: int = 128,
        max_steps: int = scene.MAX_STEPS,
    ) -> None:
        self.cameras, self.size, self.max_steps = [*cameras], size, max_steps
        self.scene: scene.Scene | None = None

    def reset(self, seed: int, instance: str) -> scene.Frame:
        """Start episode `seed` of `instance` (the same seed: the same episode in every
        instance) and return what the cameras see."""
        self.scene = scene.Scene(instance, seed, self.cameras, self.size)
        return self.render()

    def _scene(self) -> scene.Scene:
        if self.scene is None:
            raise RuntimeError("ScoopEnv: call reset(seed, instance) first")
        return self.scene

    def step(self, action: np.ndarray) -> scene.Frame:
        """Apply one action (the 12-D RoboCasa action; its first three entries are the spoon
        tip's velocity, m/s) and return what the cameras see next."""
        self._scene().step(action)
        return self.render()

    def render(self) -> scene.Frame:
        return self._scene().render()

    def proprioception(self) -> dict[str, np.ndarray]:
        return self._scene().proprioception()

    @property
    def class_names(self) -> dict[int, str]:
        return self._scene().class_names

    @property
    def steps(self) -> int:
        return self._scene().state.steps

    @property
    def success(self) -> bool:
        return self._scene().success

    @property
    def done(self) -> bool:
        return self.success or self.steps >= self.max_steps

    def in_target(self) -> float:
        """The fraction of granules in the bowl that started empty."""
        return self._scene().state.in_target()


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    in_target: float  # fraction of granules in the target bowl at the end


def instance_prompt(instance: str, prompt: str) -> str:
    """`prompt` with the training granules' class replaced by `instance`'s granule name:
    "rice. bowl." for cereal -> "cereal. bowl." (the paper's prompt change per category)."""
    granules = {scene.instance(n).granule.name for n in scene.INSTANCES}
    classes = [
        scene.instance(instance).granule.name if c in granules else c
        for c in Prompt.parse(prompt).classes
    ]
    return Prompt.parse(classes).text


class Observer:
    """What the policy sees of a frame, as its training store held it: (C, H, W) float16
    channels or (H, W, 3) uint8 RGB of the training camera. Channels come from where the
    training dataset's came from: the scene's ground truth (`GroundTruthEncoder`), or the
    policy's own models on the rendered RGB frame (`S2Policy.encode`, loaded with features)."""

    def __init__(self, policy: S2Policy, instance: str, prompt: str | None = None) -> None:
        data = policy.data
        self.obs = list(data["obs"])
        self.camera = schema.camera_base(str(data["camera"]))
        self.policy: S2Policy | None = None
        self.encoder: GroundTruthEncoder | None = None
        self.prompt = ""
        if self.obs == ["rgb"]:
            return
        feats = data.get("features") or {}
        depth = parse_section(DepthConfig, feats.get("depth") or {}, "checkpoint: depth")
        seg = parse_section(SegmentConfig, feats.get("segment") or {}, "checkpoint: segment")
        self.prompt = instance_prompt(instance, prompt or str(feats.get("prompt")))
        methods = {depth.method, seg.method}
        if methods == {"ground_truth"}:
            self.encoder = GroundTruthEncoder(scene.class_names(instance), seg, depth)
            self.channels = [list(schema.CHANNELS).index(c) for c in self.obs]
        elif "ground_truth" in methods:
            raise ValueError(
                f"this policy's dataset mixes depth.method {depth.method} and segment.method "
                f"{seg.method}; the simulator makes both channels one way: rebuild it with one"
            )
        elif policy.encoder is None:
            raise ValueError(
                "this policy was trained on model-built features: load it with its models "
                "(S2Policy.load(..., features=True, models=...)) to run it in the simulator"
            )
        else:
            self.policy = policy

    def __call__(self, frame: scene.Frame) -> np.ndarray:
        if self.policy is not None:
            return self.policy.encode(frame.images[self.camera][None], self.prompt)[0]
        if self.encoder is None:
            return frame.images[self.camera]
        z = self.encoder.observation(
            frame.segmentation[self.camera][None], frame.depth[self.camera][None], self.prompt
        )
        return z[0, self.channels]


def _lowdim(policy: S2Policy, proprioception: dict[str, np.ndarray]) -> np.ndarray:
    """One step's low-dim vector (D,), the training keys in their order."""
    keys = list(policy.data["lowdim"])
    if not keys:
        return np.zeros(0, np.float32)
    return np.concatenate([np.asarray(proprioception[k], np.float32).ravel() for k in keys])


def rollouts(
    policy: S2Policy,
    instance: str,
    seeds: Sequence[int],
    *,
    size: int,
    prompt: str | None = None,
    max_steps: int = scene.MAX_STEPS,
    batch: int = 64,
    noise_seed: int = 0,
    progress: bool = False,
) -> list[EpisodeResult]:
    """Run `policy` on episodes `seeds` of `instance`, `batch` episodes per network call, and
    return each one's result. The sampling noise restarts from `noise_seed`."""
    policy.reset(noise_seed)
    observer = Observer(policy, instance, prompt)
    to = policy.spec.n_obs_steps
    camera = observer.camera
    bar = tqdm(total=len(seeds), desc=f"rollouts {instance}", unit="episode", disable=not progress)
    results: list[EpisodeResult] = []
    for start in range(0, len(seeds), batch):
        chunk = list(seeds[start : start + batch])
        envs = [ScoopEnv([camera], size, max_steps) for _ in chunk]
        history: list[deque[tuple[np.ndarray, np.ndarray]]] = []
        for env, seed in zip(envs, chunk, strict=True):
            frame = env.reset(seed, instance)
            first = (observer(frame), _lowdim(policy, env.proprioception()))
            history.append(deque([first] * to, maxlen=to))
        while active := [i for i, env in enumerate(envs) if not env.done]:
            images = [np.stack([h[0] for h in history[i]]) for i in active]
            lowdim = [np.stack([h[1] for h in history[i]]) for i in active]
            actions = policy.predict_batch(np.stack(images), np.stack(lowdim))
            for i, chunk_actions in zip(active, actions, strict=True):
                env = envs[i]
                for action in chunk_actions:
                    frame = env.step(action)
                    history[i].append((observer(frame), _lowdim(policy, env.proprioception())))
                    if env.done:
                        break
        for env, seed in zip(envs, chunk, strict=True):
            results.append(EpisodeResult(seed, env.success, env.steps, env.in_target()))
        bar.update(len(chunk))
    bar.close()
    return results
