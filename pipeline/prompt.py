"""The prompt rule, once: what a valid prompt is and what Grounding DINO is given.

A prompt names classes separated by '.': `"Rice. Bowl"`, `"rice. bowl."` or `["rice", "bowl"]`
are the same prompt, `rice` and `bowl`. `Prompt.parse` is the only place a prompt is checked
and normalised: params.yaml's `variants.<name>.prompt` when params are parsed, `--prompt` of
the commands, a deployed policy's prompt; everything after it (the stages, the encoder, the
ground-truth masks, the trainer's simulator) takes the parsed value. `text` is what Grounding
DINO was trained on (lower case, classes separated by `. `, ending in `.`), and what the mask
and dataset stores record. Its length is bounded here, cheaply and before any model is found
(a prompt of pages is refused when params are read); the exact bound is the detector's own,
in tokens, checked against the loaded model's config
(`pipeline.features.models.grounded_sam2.check_prompt_tokens`), since a model that takes fewer
tokens (the smoke models take 64) would fail deep inside, or drop the classes past its limit.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from pipeline.errors import ConfigError

MAX_CHARS = 200  # of `text`: the real Grounding DINO takes 256 tokens, about one a character


def _quote(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


@dataclass(frozen=True)
class Prompt:
    """A parsed prompt: its classes, lower case, single-spaced, in order."""

    classes: tuple[str, ...]

    @classmethod
    def parse(cls, value: Prompt | str | Sequence[str] | Any, where: str = "prompt") -> Prompt:
        """The prompt `value` names; a ConfigError naming `where` if it names no class, a class
        holds '.', or it is longer than the text encoder takes."""
        if isinstance(value, Prompt):
            return value
        if isinstance(value, str):
            parts = value.split(".")
        elif isinstance(value, list | tuple) and all(isinstance(p, str) for p in value):
            parts = list(value)
        else:
            parts = []
        classes = tuple(c for c in (re.sub(r"\s+", " ", p).strip().lower() for p in parts) if c)
        if not classes:
            raise ConfigError(
                f"{where} is {_quote(value)}; it must name a class, e.g. 'rice. bowl.'"
            )
        for c in classes:
            if "." in c:
                raise ConfigError(f"{where}: class {c!r} contains '.', which separates classes")
        prompt = cls(classes)
        if len(prompt.text) > MAX_CHARS:
            raise ConfigError(
                f"{where} is {len(prompt.text)} characters long; the detector's text encoder "
                f"takes at most {MAX_CHARS}: name fewer or shorter classes"
            )
        return prompt

    @property
    def text(self) -> str:
        """What Grounding DINO is given and the stores record: `"rice. bowl."`."""
        return ". ".join(self.classes) + "."

    def __str__(self) -> str:
        return self.text
