"""A trained policy, loaded from a checkpoint, acting on raw camera frames: `S2Policy`.

    policy = S2Policy.load("models/s2_rice")                  # or prompt="cereal. bowl."
    actions = policy.predict(frames, lowdim)                    # (n_action_steps, A)
    policy.latency                                              # features / sampling seconds

`frames` are the last `n_obs_steps` RGB frames of the training camera ((To, H, W, 3) uint8, the
size the dataset was built at), `lowdim` the proprioception of the same steps (a mapping of
the training low-dim keys, or one (To, D) array in their order). The mask and depth channels
come from the same `SpatialSemanticEncoder` the dataset was built with, with the prompt,
models and thresholds recorded in the checkpoint (each overridable), quantised exactly as the
dataset stores them: on the same frames, thread count and batching, bit for bit what it saw in
training (elsewhere, float rounding in the models can move a depth value by a float16 ulp).
A checkpoint whose depth was normalised per episode is refused: that needs the whole episode,
which a robot loop does not have.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.config import (
    DepthConfig,
    ModelRef,
    ModelsConfig,
    RayConfig,
    SegmentConfig,
    parse_section,
)
from pipeline.execution.threads import model_threads, torch_threads
from pipeline.features.channels import spatial_semantic, stored_depth, stored_mask
from pipeline.features.encoder import SpatialSemanticEncoder
from pipeline.features.models.loading import ROLES, Role, resolve_device
from pipeline.prompt import Prompt
from trainer.checkpoint import CheckpointError, checkpoint_path, load_checkpoint
from trainer.episodes import resize_frames
from trainer.model import ModelSpec, PolicyNet, sample_actions
from trainer.normalize import Normalizer
from trainer.train import make_ema
from trainer.windows import model_images

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Latency:
    """Seconds the last `predict` spent computing features and sampling actions."""

    features_s: float
    sampling_s: float

    @property
    def total_s(self) -> float:
        return self.features_s + self.sampling_s


def recorded_models(features: dict[str, Any]) -> ModelsConfig:
    """The feature models a dataset was built with, as its provenance names them."""
    recorded = features.get("models") or {}
    refs = {
        role: ModelRef(str(m["id"]), str(m.get("revision") or "main"))
        for role, m in recorded.items()
        if role in ROLES
    }
    return ModelsConfig(**refs)  # type: ignore[arg-type]


class S2Policy:
    """The EMA network of a checkpoint, its normaliser, and (for mask/depth) the encoder."""

    def __init__(
        self,
        state: dict[str, Any],
        *,
        source: str = "checkpoint",
        prompt: str | None = None,
        models: ModelsConfig | None = None,
        segment: SegmentConfig | None = None,
        inference_steps: int | None = None,
        seed: int = 0,
        device: str = "cpu",
        features: bool = True,
        check_weights: bool = True,
    ) -> None:
        self.state = state
        self.data: dict[str, Any] = state["data"]
        self.config: dict[str, Any] = state["config"]
        self.obs: list[str] = list(self.data["obs"])
        self.device = torch.device(resolve_device(device))
        self.spec = ModelSpec.from_dict(state["spec"])
        self.net = PolicyNet(self.spec)
        self.net.load_state_dict(state["model"])
        ema = make_ema(self.net)
        ema.load_state_dict(state["ema"])
        ema.copy_to(self.net.parameters())
        self.net.to(self.device).eval()
        self.normalizer = Normalizer.from_state(state["normalizer"])
        self.inference_steps = int(inference_steps or self.config["inference_steps"])
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        self.latency = Latency(0.0, 0.0)
        self.encoder: SpatialSemanticEncoder | None = None
        self.prompt: Prompt | None = None
        if int(state["step"]) < int(self.config["steps"]):
            log.warning(
                "%s: an unfinished run (step %s of %s)", source, state["step"], self.config["steps"]
            )
        if features and self.obs != ["rgb"]:
            self._encoder(source, prompt, models, segment, check_weights)

    @classmethod
    def load(cls, checkpoint: str | Path, **options: Any) -> S2Policy:
        """Load `checkpoint` (a file, or models/<experiment>); `options` as the constructor's:
        `prompt`, `models`, `segment` override the recorded ones, `inference_steps` the
        experiment's, `seed` the sampling noise, `device`; `check_weights=False` accepts feature
        models whose weights differ from the dataset's."""
        path = checkpoint_path(checkpoint)
        return cls(load_checkpoint(path), source=str(path), **options)

    # -- features ---------------------------------------------------------------------------

    def _encoder(
        self,
        source: str,
        prompt: str | None,
        models: ModelsConfig | None,
        segment: SegmentConfig | None,
        check_weights: bool,
    ) -> None:
        feats = self.data.get("features") or {}
        depth = parse_section(DepthConfig, feats.get("depth") or {}, f"{source}: depth")
        if "depth" in self.obs and depth.normalize == "episode":
            raise CheckpointError(
                f"{source}: trained on depth normalised per episode, which needs the whole "
                "episode and cannot run on live frames; rebuild the dataset with "
                "depth.normalize: frame and retrain"
            )
        seg = segment or parse_section(
            SegmentConfig, feats.get("segment") or {}, f"{source}: segment"
        )
        self.prompt = Prompt.parse(prompt or feats.get("prompt"), f"{source}: prompt")
        self.encoder = SpatialSemanticEncoder(models or recorded_models(feats), seg, depth)
        if check_weights:
            self._check_weights(source, feats.get("models") or {})
        if feats.get("smoke_models") or self.encoder.smoke(self._roles()):
            log.warning("%s: smoke models: its actions are not meaningful", source)

    def _roles(self) -> list[Role]:
        roles: list[Role] = []
        if "mask" in self.obs:
            roles += ["detector", "segmenter"]
        if "depth" in self.obs:
            roles.append("depth")
        return roles

    def _check_weights(self, source: str, recorded: dict[str, Any]) -> None:
        assert self.encoder is not None
        for role in self._roles():
            want = (recorded.get(role) or {}).get("weights_sha256")
            got = self.encoder.model_provenance(role)["weights_sha256"]
            if want != got:
                raise CheckpointError(
                    f"{source}: the {role} model's weights (sha256 {str(got)[:12]}) are not the "
                    f"ones its dataset was built with ({str(want)[:12]}); point `models` at "
                    "those, or pass check_weights=False to use these knowingly"
                )

    def observation(self, frames: np.ndarray) -> np.ndarray:
        """Raw RGB frames (To, H, W, 3) uint8 -> the images as the training store held them:
        spatial-semantic channels (To, C, H, W) float16, or the RGB frames themselves."""
        frames = np.asarray(frames)
        want = (self.spec.n_obs_steps, *self.data["frame_hw"], 3)
        if frames.shape != want or frames.dtype != np.uint8:
            raise ValueError(f"frames must be {want} uint8 RGB, got {frames.shape} {frames.dtype}")
        return frames if self.obs == ["rgb"] else self.encode(frames)

    def encode(self, frames: np.ndarray, prompt: str | None = None) -> np.ndarray:
        """Any number of RGB frames (N, H, W, 3) uint8 -> their mask and/or depth channels
        (N, C, H, W) float16 as the stores quantise them, with `prompt` (default the policy's:
        a simulator names each instance's granules)."""
        if self.encoder is None or self.prompt is None:
            raise RuntimeError("this S2Policy was loaded with features=False")
        # The stages' thread rule (default 1), so a frame's features are a dataset's bits.
        with torch_threads(model_threads(RayConfig())):
            return self._encode(frames, Prompt.parse(prompt) if prompt else self.prompt)

    def _encode(self, frames: np.ndarray, parsed: Prompt) -> np.ndarray:
        assert self.encoder is not None
        if self.obs == ["mask", "depth"]:
            return self.encoder.observation(frames, parsed)
        # One channel: compute only it, quantised as the stores do.
        mask = np.zeros(frames.shape[:3], np.uint8)
        depth = np.zeros(frames.shape[:3], np.float16)
        if "mask" in self.obs:
            mask = stored_mask(self.encoder.masks(frames, parsed).mask)
        else:
            depth = stored_depth(self.encoder.depth(frames))
        return spatial_semantic(mask, depth)[:, [0 if self.obs == ["mask"] else 1]]

    # -- actions ----------------------------------------------------------------------------

    def lowdim_vector(self, lowdim: Mapping[str, np.ndarray] | np.ndarray | None) -> np.ndarray:
        """(To, D) float32 from a mapping of the training low-dim keys or an array."""
        to, keys = self.spec.n_obs_steps, list(self.data["lowdim"])
        if lowdim is None or isinstance(lowdim, np.ndarray):
            vec = np.zeros((to, 0), np.float32) if lowdim is None else np.asarray(lowdim)
        else:
            if missing := [k for k in keys if k not in lowdim]:
                raise ValueError(f"lowdim lacks {missing[0]!r}; the policy takes {keys}")
            vec = np.concatenate([np.asarray(lowdim[k]).reshape(to, -1) for k in keys], axis=1)
        if vec.shape != (to, self.spec.lowdim_dim):
            raise ValueError(
                f"lowdim must be ({to}, {self.spec.lowdim_dim}) ({', '.join(keys) or 'none'}), "
                f"got {vec.shape}"
            )
        return vec.astype(np.float32)

    def act(self, images: torch.Tensor, lowdim: torch.Tensor) -> torch.Tensor:
        """Prepared batches ((B, To, C, H, W) in [-1, 1], (B, To, D) normalised) -> (B, horizon,
        A) normalised actions, by DDIM with `inference_steps` steps."""
        with torch.no_grad():
            cond = self.net.condition(images.to(self.device), lowdim.to(self.device))
            return sample_actions(self.net, cond, self.inference_steps, self.generator).cpu()

    def executed(self, actions: torch.Tensor) -> torch.Tensor:
        """The steps of a horizon a robot executes: from the current observation on."""
        first = self.spec.n_obs_steps - 1
        return actions[..., first : first + int(self.data["n_action_steps"]), :]

    def predict_observation(
        self, images: np.ndarray, lowdim: Mapping[str, np.ndarray] | np.ndarray | None
    ) -> np.ndarray:
        """The action chunk from images as the training store holds them (what `observation`
        returns, or a dataset's own rows) and raw low-dim: (n_action_steps, A) float32."""
        return self.predict_batch(np.asarray(images)[None], self.lowdim_vector(lowdim)[None])[0]

    def predict_batch(self, images: np.ndarray, lowdim: np.ndarray) -> np.ndarray:
        """Several observations in one network call: images (B, To, ...) as the store holds
        them, raw low-dim (B, To, D) -> (B, n_action_steps, A) in the demonstrations' units."""
        rgb = self.obs == ["rgb"]
        x = model_images(resize_frames(np.asarray(images), self.spec.image_hw, rgb), rgb)
        low = self.normalizer.lowdim(torch.from_numpy(np.asarray(lowdim, np.float32)))
        return self.normalizer.action.inverse(self.executed(self.act(x, low))).numpy()

    def predict(
        self, frames: np.ndarray, lowdim: Mapping[str, np.ndarray] | np.ndarray | None = None
    ) -> np.ndarray:
        """Raw RGB frames (To, H, W, 3) uint8 and proprioception -> (n_action_steps, A) actions
        in the demonstrations' units. `latency` then holds this call's split."""
        t0 = time.perf_counter()
        images = self.observation(frames)
        t1 = time.perf_counter()
        actions = self.predict_observation(images, lowdim)
        self.latency = Latency(t1 - t0, time.perf_counter() - t1)
        return actions

    def reset(self, seed: int | None = None) -> None:
        """Restart the sampling noise (from `seed`, default the one given at load)."""
        self.generator.manual_seed(self.seed if seed is None else seed)
