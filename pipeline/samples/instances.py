"""The scooping scene's instances: what the granules, the bowls and the table look like.

An instance changes appearance only, never geometry that an action depends on: the bowls, the
heap and the spoon have the same sizes and heights in every instance, so one demonstration's
actions fit every instance's pictures (the same seed gives the same motion). What differs is
what a camera sees: the granules' colour, shape and markings (rice grains, cereal rings,
lentils, beans, creased coffee beans, couscous), the bowls' colour and rim pattern, and the
table's texture. That is the category shift S²-Diffusion is about: a policy that learned the
task from one instance's pixels meets another's.

`TRAINING_INSTANCES` and `UNSEEN_INSTANCES` are disjoint; the category-transfer benchmark
trains on a training instance and evaluates on it and on every unseen one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class Granule:
    """One kind of granule. `size` are the half-axes of one grain (metres, the same order of
    size for every kind, so the heap's footprint does not change); `jitter` the fraction by
    which grains' colours vary; `shape` how a grain is drawn."""

    name: str  # the segmentation class name, and what a prompt calls it
    colour: RGB
    size: tuple[float, float]
    shape: Literal["grain", "ring", "crease"] = "grain"
    jitter: float = 0.06


@dataclass(frozen=True)
class Bowl:
    """The bowls' glaze and the pattern on their rim."""

    colour: RGB
    rim_colour: RGB
    rim: Literal["solid", "dots", "stripes", "checker", "band"] = "solid"


@dataclass(frozen=True)
class Table:
    """The table top: `kind` picks the texture, drawn from two colours at `scale` metres."""

    kind: Literal["wood", "marble", "check", "mat", "flat"]
    colour: RGB
    colour2: RGB = (0, 0, 0)
    scale: float = 0.03


@dataclass(frozen=True)
class Instance:
    name: str
    granule: Granule
    bowl: Bowl
    table: Table

    @property
    def instruction(self) -> str:
        return f"scoop the {self.granule.name} into the empty bowl"


RICE = Granule("rice", (236, 230, 208), (0.0060, 0.0030))
COUSCOUS = Granule("couscous", (222, 184, 100), (0.0038, 0.0036), jitter=0.08)
CEREAL = Granule("cereal", (150, 92, 38), (0.0080, 0.0070), "ring", jitter=0.12)
LENTILS = Granule("lentils", (214, 96, 40), (0.0050, 0.0048))
BEANS = Granule("beans", (112, 22, 32), (0.0075, 0.0048), jitter=0.10)
COFFEE = Granule("coffee beans", (78, 46, 26), (0.0070, 0.0052), "crease", jitter=0.10)

INSTANCES: dict[str, Instance] = {
    i.name: i
    for i in (
        Instance(
            "rice",
            RICE,
            Bowl((176, 186, 200), (90, 110, 150)),
            Table("wood", (160, 118, 78), (124, 86, 54)),
        ),
        Instance(
            "couscous",
            COUSCOUS,
            Bowl((232, 232, 226), (40, 120, 60), "stripes"),
            Table("mat", (96, 108, 80), (80, 92, 66)),
        ),
        Instance(
            "cereal",
            CEREAL,
            Bowl((196, 58, 48), (248, 238, 220), "dots"),
            Table("check", (226, 226, 220), (60, 92, 172), 0.028),
        ),
        Instance(
            "lentils",
            LENTILS,
            Bowl((64, 146, 88), (232, 204, 64), "checker"),
            Table("marble", (226, 226, 222), (140, 140, 152)),
        ),
        Instance(
            "beans",
            BEANS,
            Bowl((236, 204, 82), (120, 60, 20), "band"),
            Table("wood", (88, 58, 38), (58, 38, 26), 0.02),
        ),
        Instance(
            "coffee",
            COFFEE,
            Bowl((44, 44, 50), (214, 214, 214), "stripes"),
            Table("mat", (42, 82, 150), (34, 68, 128)),
        ),
    )
}
TRAINING_INSTANCES = ("rice", "couscous")
UNSEEN_INSTANCES = ("cereal", "lentils", "beans", "coffee")


def instance(name: str) -> Instance:
    """The instance called `name`; ValueError naming the known ones otherwise."""
    if name not in INSTANCES:
        raise ValueError(f"unknown instance {name!r} (known: {', '.join(INSTANCES)})")
    return INSTANCES[name]
