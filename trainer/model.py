"""The S²-Diffusion network: a ResNet-18 image encoder and a FiLM-conditioned 1-D U-Net.

The image encoder is transformers' `ResNetModel`, by default in its ResNet-18 configuration
(`resnet_widths` picks fewer or narrower stages), with as many
input channels as the observation has (2 for mask + depth, 1, or 3 for RGB), every BatchNorm
replaced by GroupNorm (num_features // 16 groups, as diffusion_policy does: batch statistics
do not suit small, correlated batches), trained from scratch, average-pooled to 512 features.
Training crops each image at random, evaluation and deployment at the centre.

The U-Net is ours (diffusers' `UNet1DModel` has no global conditioning) and follows
diffusion_policy's `ConditionalUnet1D`: residual blocks of two Conv1d-GroupNorm-Mish layers,
each block modulated by FiLM (a per-channel scale and bias) computed from the diffusion step's
sinusoidal embedding concatenated with the observation features of every observation step.
It denoises a whole action sequence; DDIM (diffusers) with `prediction_type="sample"` makes it
predict the clean actions, trained with an MSE loss.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from torch import nn
from transformers import ResNetConfig, ResNetModel

TRAIN_TIMESTEPS = 100
RESNET18 = (64, 128, 256, 512)  # ResNet-18's stage widths
KEYPOINTS = 32  # spatial-softmax keypoints (robomimic's default)
KEYPOINT_FEATURES = 64  # per image with `keypoints`; `avg` gives the last stage's width


@dataclass(frozen=True)
class ModelSpec:
    """Everything that fixes the network's shapes; kept in checkpoints as a plain dict."""

    in_channels: int
    image_hw: tuple[int, int]
    lowdim_dim: int
    action_dim: int
    horizon: int
    n_obs_steps: int
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    crop: float = 0.9
    pool: str = "keypoints"
    resnet_widths: tuple[int, ...] = RESNET18

    @property
    def crop_hw(self) -> tuple[int, int]:
        h, w = self.image_hw
        return max(1, round(h * self.crop)), max(1, round(w * self.crop))

    @property
    def feature_hw(self) -> tuple[int, int]:
        """The ResNet's last feature map for the crop: the stem quarters a side, every stage
        after the first halves it, rounding up (32x in all for ResNet-18's four stages)."""
        h, w = self.crop_hw
        scale = 4 * 2 ** (len(self.resnet_widths) - 1)
        return -(-h // scale), -(-w // scale)

    @property
    def image_features(self) -> int:
        return KEYPOINT_FEATURES if self.pool == "keypoints" else self.resnet_widths[-1]

    @property
    def cond_dim(self) -> int:
        return self.n_obs_steps * (self.image_features + self.lowdim_dim)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for key in ("image_hw", "down_dims", "resnet_widths"):
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelSpec:
        """Checkpoints from before `resnet_widths` existed hold ResNet-18 (the default)."""
        keys = ("image_hw", "down_dims", "resnet_widths")
        tuples: dict[str, Any] = {k: tuple(d[k]) for k in keys if k in d}
        return cls(**{**d, **tuples})


# -- image encoder ------------------------------------------------------------------------------


def _group_norm(module: nn.Module) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(child.num_features // 16, child.num_features))
        else:
            _group_norm(child)


def resnet(in_channels: int, widths: tuple[int, ...] = RESNET18) -> ResNetModel:
    """A ResNet of two basic blocks per stage with GroupNorm, randomly initialised: ResNet-18
    (11.2 M parameters for 2 channels) with the default widths. Fewer, narrower stages keep a
    finer last feature map on small images and cost a fraction (`resnet_widths` in params)."""
    config = ResNetConfig(
        layer_type="basic",
        depths=[2] * len(widths),
        hidden_sizes=list(widths),
        embedding_size=widths[0],
        num_channels=in_channels,
    )
    model = ResNetModel(config)
    _group_norm(model)
    return model


def crop(
    images: torch.Tensor, hw: tuple[int, int], generator: torch.Generator | None
) -> torch.Tensor:
    """Crop (N, C, H, W) to `hw`: at random offsets per image with a generator, else centred."""
    n, c, h, w = images.shape
    ch, cw = hw
    if (ch, cw) == (h, w):
        return images
    if generator is None:
        top, left = (h - ch) // 2, (w - cw) // 2
        return images[:, :, top : top + ch, left : left + cw]
    tops = torch.randint(0, h - ch + 1, (n,), generator=generator)
    lefts = torch.randint(0, w - cw + 1, (n,), generator=generator)
    rows = (tops[:, None] + torch.arange(ch))[:, None, :, None]
    cols = (lefts[:, None] + torch.arange(cw))[:, None, None, :]
    index = (torch.arange(n)[:, None, None, None], torch.arange(c)[None, :, None, None])
    return images[tuple(i.to(images.device) for i in (*index, rows, cols))]


class SpatialSoftmax(nn.Module):
    """Keypoints of a feature map: a 1x1 convolution to K maps, a softmax over each map's
    positions (learned temperature), and the expected (x, y) in [-1, 1] of each -> (N, 2K),
    then a linear layer to `out` features (robomimic's VisualCore, diffusion_policy's image
    encoder). At initialisation every map is near uniform, so the features are near zero."""

    def __init__(self, width: int, keypoints: int, out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(width, keypoints, 1)
        self.temperature = nn.Parameter(torch.ones(1))
        self.linear = nn.Linear(2 * keypoints, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.conv(x)
        n, k, h, w = maps.shape
        att = torch.softmax(maps.flatten(2) / self.temperature, dim=-1).view(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device)
        points = torch.cat([(att.sum(2) * xs).sum(-1), (att.sum(3) * ys).sum(-1)], dim=-1)
        return self.linear(points)


class ImageEncoder(nn.Module):
    """(N, C, H, W) in [-1, 1] -> (N, features): crop, ResNet, pool.

    `keypoints` pools by spatial softmax (64 features), `avg` by the mean over positions (the
    last stage's width: 512, torchvision's resnet18 without its classifier). Average-pooled
    features after a ReLU share a large positive offset; with Adam, every FiLM weight reading
    them then moves the same way each step, which drowns the conditioning: measured here, a few
    episodes that keypoints (or low-dim alone) fit in 200 steps stay at the unconditional loss
    with `avg`.
    """

    def __init__(
        self,
        in_channels: int,
        crop_hw: tuple[int, int],
        pool: str = "keypoints",
        widths: tuple[int, ...] = RESNET18,
    ) -> None:
        super().__init__()
        self.crop_hw = crop_hw
        self.resnet = resnet(in_channels, widths)
        keypoints = pool == "keypoints"
        self.pool = SpatialSoftmax(widths[-1], KEYPOINTS, KEYPOINT_FEATURES) if keypoints else None

    def forward(
        self, images: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        x = crop(images, self.crop_hw, generator if self.training else None)
        if self.pool is None:
            return self.resnet(pixel_values=x).pooler_output.flatten(1)
        return self.pool(self.resnet(pixel_values=x).last_hidden_state)


# -- 1-D conditional U-Net ----------------------------------------------------------------------


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step, then a small MLP."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000) / (half - 1)))
        angles = t.float()[:, None] * freqs[None]
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))


def conv_block(c_in: int, c_out: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish()
    )


class FiLMBlock(nn.Module):
    """Two conv blocks; the condition scales and shifts every channel between them."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.first = conv_block(c_in, c_out, kernel, groups)
        self.second = conv_block(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.first(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        return self.second(out * scale + bias) + self.residual(x)


class Level(nn.Module):
    """One resolution of the U-Net: two FiLM blocks, then a down- or up-sampling (or none)."""

    def __init__(self, first: FiLMBlock, second: FiLMBlock, resample: nn.Module) -> None:
        super().__init__()
        self.first, self.second, self.resample = first, second, resample

    def blocks(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.second(self.first(x, cond), cond)


class ConditionalUnet1D(nn.Module):
    """(B, T, A) noisy actions, (B,) diffusion steps, (B, cond) features -> (B, T, A).

    Widths `down_dims` going down (T halves at each level but the last), back up with skip
    connections, and a last convolution to the action width.
    """

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        k, g = spec.kernel_size, spec.n_groups
        dims = [spec.action_dim, *spec.down_dims]
        cond = spec.step_embed_dim + spec.cond_dim
        self.step = StepEmbedding(spec.step_embed_dim)
        pairs = list(itertools.pairwise(dims))
        self.down = nn.ModuleList(
            Level(
                FiLMBlock(a, b, cond, k, g),
                FiLMBlock(b, b, cond, k, g),
                nn.Conv1d(b, b, 3, 2, 1) if i < len(pairs) - 1 else nn.Identity(),
            )
            for i, (a, b) in enumerate(pairs)
        )
        mid = dims[-1]
        self.mid = Level(
            FiLMBlock(mid, mid, cond, k, g), FiLMBlock(mid, mid, cond, k, g), nn.Identity()
        )
        self.up = nn.ModuleList(
            Level(
                FiLMBlock(2 * b, a, cond, k, g),
                FiLMBlock(a, a, cond, k, g),
                nn.ConvTranspose1d(a, a, 4, 2, 1),
            )
            for a, b in pairs[1:][::-1]
        )
        self.final = nn.Sequential(
            conv_block(dims[1], dims[1], k, g), nn.Conv1d(dims[1], dims[0], 1)
        )

    def forward(
        self, sample: torch.Tensor, t: torch.Tensor, features: torch.Tensor
    ) -> torch.Tensor:
        cond = torch.cat([self.step(t.expand(len(sample))), features], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for level in self.down:
            assert isinstance(level, Level)
            x = level.blocks(x, cond)
            skips.append(x)
            x = level.resample(x)
        x = self.mid.blocks(x, cond)
        for level in self.up:
            assert isinstance(level, Level)
            x = level.resample(level.blocks(torch.cat([x, skips.pop()], dim=1), cond))
        return self.final(x).transpose(1, 2)


# -- the policy network -------------------------------------------------------------------------


class PolicyNet(nn.Module):
    """Observation features (every observation step's image and low-dim) condition the U-Net."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        self.encoder = ImageEncoder(spec.in_channels, spec.crop_hw, spec.pool, spec.resnet_widths)
        self.unet = ConditionalUnet1D(spec)

    def condition(
        self, images: torch.Tensor, lowdim: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """(B, To, C, H, W) images and (B, To, D) low-dim -> (B, cond_dim)."""
        b, to = images.shape[:2]
        feats = self.encoder(images.flatten(0, 1), generator).view(b, to, -1)
        return torch.cat([feats, lowdim], dim=-1).flatten(1)

    def forward(self, sample: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.unet(sample, t, cond)


def make_scheduler() -> DDIMScheduler:
    """DDIM over 100 training steps predicting the clean sample (diffusion_policy's betas)."""
    return DDIMScheduler(
        num_train_timesteps=TRAIN_TIMESTEPS,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type="sample",
    )


def diffusion_loss(
    net: PolicyNet,
    scheduler: DDIMScheduler,
    images: torch.Tensor,
    lowdim: torch.Tensor,
    action: torch.Tensor,
    generator: torch.Generator,
) -> torch.Tensor:
    """MSE between the clean actions and the network's prediction from a noised copy."""
    cond = net.condition(images, lowdim, generator)
    noise = torch.randn(action.shape, generator=generator).to(action.device)
    t = torch.randint(0, TRAIN_TIMESTEPS, (len(action),), generator=generator).to(action.device)
    noisy = scheduler.add_noise(action, noise, t)  # type: ignore[arg-type]
    return F.mse_loss(net(noisy, t, cond), action)


@torch.no_grad()
def sample_actions(
    net: PolicyNet,
    cond: torch.Tensor,
    steps: int,
    generator: torch.Generator,
) -> torch.Tensor:
    """(B, horizon, A) normalised actions by `steps` DDIM steps from Gaussian noise (eta 0: the
    noise drawn from `generator` fixes the result)."""
    spec = net.spec
    scheduler = make_scheduler()
    scheduler.set_timesteps(steps)
    x = torch.randn((len(cond), spec.horizon, spec.action_dim), generator=generator)
    x = x.to(cond.device)
    for t in scheduler.timesteps:
        out = net(x, t.to(cond.device), cond)
        x = scheduler.step(out, t, x, return_dict=False)[0]
    return x
