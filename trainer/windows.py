"""Training windows: `horizon` consecutive steps of one episode, as diffusion_policy's
SequenceSampler cuts them (a window may start up to `n_obs_steps - 1` steps before its episode's
first frame and end up to `n_action_steps - 1` steps after its last, the missing steps repeating
the edge frame), and the normalised batches the model takes from loaded episodes."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from trainer.episodes import Episodes
from trainer.normalize import Normalizer

# -- windows --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Windows:
    """Window `i` covers frames start[i] .. start[i] + length - 1, clipped to its episode's
    first[i] .. last[i] (edge frames repeated); indices into the loaded arrays."""

    start: np.ndarray
    first: np.ndarray
    last: np.ndarray

    def __len__(self) -> int:
        return len(self.start)

    def frames(self, rows: np.ndarray, length: int) -> np.ndarray:
        """(len(rows), length) frame indices of the first `length` steps of windows `rows`."""
        idx = self.start[rows, None] + np.arange(length)
        return np.clip(idx, self.first[rows, None], self.last[rows, None])


def min_length(horizon: int, n_obs: int, n_act: int) -> int:
    """The shortest episode that has a window."""
    return horizon - (n_obs - 1) - (n_act - 1)


def make_windows(
    episode_ends: Sequence[int] | np.ndarray, horizon: int, n_obs: int, n_act: int
) -> Windows:
    """Every window of every episode (cumulative exclusive `episode_ends`), in order."""
    pad_before, pad_after = n_obs - 1, n_act - 1
    parts: list[tuple[np.ndarray, int, int]] = []
    begin = 0
    for end in (int(e) for e in episode_ends):
        rel = np.arange(-pad_before, end - begin - horizon + pad_after + 1)
        parts.append((begin + rel, begin, end - 1))
        begin = end
    if not parts:
        empty = np.zeros(0, np.int64)
        return Windows(empty, empty, empty)
    return Windows(
        np.concatenate([p[0] for p in parts]).astype(np.int64),
        np.concatenate([np.full(len(p[0]), p[1]) for p in parts]).astype(np.int64),
        np.concatenate([np.full(len(p[0]), p[2]) for p in parts]).astype(np.int64),
    )


# -- batches ------------------------------------------------------------------------------------


def model_images(frames: np.ndarray, rgb: bool) -> torch.Tensor:
    """Stored frames -> the model's input, (..., C, H, W) float32 in [-1, 1]: RGB uint8
    (..., H, W, 3) is moved channels-first and scaled by 1/255; spatial-semantic channels
    (float16 in [0, 1]) are taken as they are. Training, evaluation and S2Policy all use this."""
    t = torch.from_numpy(np.ascontiguousarray(frames))
    t = t.movedim(-1, -3).contiguous().float().div_(255.0) if rgb else t.float()
    return t.mul_(2.0).sub_(1.0)


@dataclass(frozen=True)
class Batch:
    images: torch.Tensor  # (B, n_obs_steps, C, H, W) float32 in [-1, 1]
    lowdim: torch.Tensor  # (B, n_obs_steps, D) normalised
    action: torch.Tensor  # (B, horizon, A) normalised


@dataclass(frozen=True)
class WindowSet:
    """Windows over loaded episodes, turned into normalised batches."""

    episodes: Episodes
    windows: Windows
    normalizer: Normalizer
    rgb: bool
    horizon: int
    n_obs_steps: int

    def __len__(self) -> int:
        return len(self.windows)

    def batch(self, rows: np.ndarray) -> Batch:
        """Windows `rows` (indices into `windows`): a few gathers, no per-frame reads."""
        obs = self.windows.frames(rows, self.n_obs_steps)
        act = self.windows.frames(rows, self.horizon)
        ep = self.episodes
        return Batch(
            model_images(ep.images.take(obs), self.rgb),
            self.normalizer.lowdim(torch.from_numpy(ep.lowdim[obs])),
            self.normalizer.action(torch.from_numpy(ep.action[act])),
        )


def window_set(
    episodes: Episodes, normalizer: Normalizer, rgb: bool, horizon: int, n_obs: int, n_act: int
) -> WindowSet:
    """Every window of `episodes` (diffusion_policy's padding), batched as the model takes it."""
    windows = make_windows(episodes.ends, horizon, n_obs, n_act)
    return WindowSet(episodes, windows, normalizer, rgb, horizon, n_obs)
