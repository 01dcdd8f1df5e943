"""Drawing the scooping scene: camera images and, from the same strokes, their ground truth.

Every stroke writes three things into the same pixels at once: the colour (the camera image),
the object's class id (the segmentation map, as robosuite renders `<camera>_segmentation_class`)
and its distance from the camera (the depth map, metres along the optical axis, as robosuite's
real depth). So the ground-truth mask of a class is exactly the set of pixels showing that
object, by construction, and the three maps can never disagree.

Cameras look straight down at the table through a pinhole (an object nearer the camera, like
the lifted spoon, is drawn larger). Numpy only; each shape touches only its bounding box, and
the table texture is computed once per instance, camera and size, so a 64x64 frame costs well
under a millisecond.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from pipeline.samples.instances import RGB, Bowl, Instance, Table, instance

# Segmentation class ids (`CLASS_NAMES[i]` is id i; id 1 is named after the instance's granule).
TABLE, GRANULES, BOWL, SPOON = 0, 1, 2, 3
SEGMENTATION_DTYPE = np.dtype(np.int32)  # robosuite's


@dataclass(frozen=True)
class CameraSpec:
    """A downward camera: over table point `centre`, `height` metres up, seeing `half_width`
    metres of table either side of the centre; `tint` scales its colours (exposure)."""

    name: str
    centre: tuple[float, float]
    height: float
    half_width: float
    tint: float = 1.0


class Canvas:
    """An image with its ground truth: rgb (S,S,3) uint8, class ids (S,S), depth (S,S) metres."""

    def __init__(self, rgb: np.ndarray, seg: np.ndarray, depth: np.ndarray) -> None:
        self.rgb, self.seg, self.depth = rgb, seg, depth

    def copy(self) -> Canvas:
        return Canvas(self.rgb.copy(), self.seg.copy(), self.depth.copy())

    def paint(
        self,
        box: tuple[int, int, int, int],
        inside: np.ndarray,
        colour: np.ndarray,
        cls: int,
        depth: float | np.ndarray,
    ) -> None:
        """Write colour, class and depth at the `inside` pixels of `box` (y0, y1, x0, x1).
        `colour` is (3,) or per pixel (h, w, 3); `depth` a number or per pixel (h, w)."""
        y0, y1, x0, x1 = box
        self.rgb[y0:y1, x0:x1][inside] = colour if np.ndim(colour) == 1 else colour[inside]
        self.seg[y0:y1, x0:x1][inside] = cls
        self.depth[y0:y1, x0:x1][inside] = depth[inside] if isinstance(depth, np.ndarray) else depth


class View:
    """One camera at one image size: projection, and shapes drawn through it."""

    def __init__(self, spec: CameraSpec, size: int) -> None:
        self.spec, self.size = spec, size
        self.focal = size / 2 * spec.height / spec.half_width  # pixels
        ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
        self.xs, self.ys = xs, ys

    def scale(self, z: float) -> float:
        """Pixels per metre at height z."""
        return self.focal / (self.spec.height - z)

    def project(self, xy: np.ndarray, z: float | np.ndarray) -> np.ndarray:
        """World (..., 2) at height z -> pixel coordinates (..., 2) (x, y), pixel centres at
        integers."""
        centre = np.asarray(self.spec.centre)
        s = self.focal / (self.spec.height - np.asarray(z, dtype=np.float64))
        return (np.asarray(xy) - centre) * np.asarray(s)[..., None] + self.size / 2 - 0.5

    def table_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """World coordinates of every pixel's ray where it meets the table (z = 0)."""
        k = self.spec.height / self.focal
        cx, cy = self.spec.centre
        return cx + (self.xs + 0.5 - self.size / 2) * k, cy + (self.ys + 0.5 - self.size / 2) * k

    def box(self, centre: np.ndarray, radius: float) -> tuple[int, int, int, int] | None:
        x0, x1 = max(0, int(centre[0] - radius)), min(self.size, int(centre[0] + radius) + 2)
        y0, y1 = max(0, int(centre[1] - radius)), min(self.size, int(centre[1] + radius) + 2)
        return (y0, y1, x0, x1) if x0 < x1 and y0 < y1 else None

    def offsets(self, box: tuple[int, int, int, int], c: np.ndarray) -> tuple[np.ndarray, ...]:
        y0, y1, x0, x1 = box
        return self.xs[y0:y1, x0:x1] - c[0], self.ys[y0:y1, x0:x1] - c[1]

    def ellipse(
        self,
        canvas: Canvas,
        xy: np.ndarray,
        z: float,
        axes: tuple[float, float],
        angle: float,
        colour: np.ndarray,
        cls: int,
        hole: float = 0.0,
    ) -> None:
        """A filled ellipse lying flat at height z (half-axes in metres, rotated by `angle`);
        `hole` > 0 leaves out the inner ellipse of that relative size (a ring)."""
        c = self.project(xy, z)
        s = self.scale(z)
        a, b = max(axes[0] * s, 0.5), max(axes[1] * s, 0.5)
        box = self.box(c, max(a, b) + 1)
        if box is None:
            return
        dx, dy = self.offsets(box, c)
        cos, sin = math.cos(angle), math.sin(angle)
        u, v = (dx * cos + dy * sin) / a, (dy * cos - dx * sin) / b
        d2 = u * u + v * v
        inside = d2 <= 1.0
        if hole:
            inside &= d2 >= hole * hole
        if inside.any():
            canvas.paint(box, inside, colour, cls, self.spec.height - z)

    def ellipses(
        self,
        canvas: Canvas,
        xy: np.ndarray,
        z: np.ndarray,
        axes: tuple[float, float],
        angles: np.ndarray,
        colours: np.ndarray,
        cls: int,
        hole: float = 0.0,
        crease: float = 0.0,
    ) -> None:
        """Many small ellipses at once (grains), later ones over earlier ones: n centres xy
        (n, 2) at heights z (n,), one size, n angles and colours (n, 3). `hole`: rings;
        `crease` > 0 darkens a line along each one's long axis to that fraction of colour."""
        if not len(xy):
            return
        c = self.project(xy, z)  # (n, 2)
        s = self.focal / (self.spec.height - z)
        a = np.maximum(axes[0] * s, 0.5)[:, None, None]
        b = np.maximum(axes[1] * s, 0.5)[:, None, None]
        reach = float(np.max(a)) + 1
        lo, hi = c.min(axis=0) - reach, c.max(axis=0) + reach
        x0, x1 = max(0, int(lo[0])), min(self.size, int(hi[0]) + 2)
        y0, y1 = max(0, int(lo[1])), min(self.size, int(hi[1]) + 2)
        if x0 >= x1 or y0 >= y1:
            return
        dx = self.xs[None, y0:y1, x0:x1] - c[:, 0, None, None]
        dy = self.ys[None, y0:y1, x0:x1] - c[:, 1, None, None]
        cos, sin = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
        u, v = (dx * cos + dy * sin) / a, (dy * cos - dx * sin) / b
        d2 = u * u + v * v
        inside = d2 <= 1.0
        if hole:
            inside &= d2 >= hole * hole
        hit = inside.any(axis=0)
        if not hit.any():
            return
        n = len(xy)
        top = n - 1 - np.argmax(inside[::-1], axis=0)  # the last grain drawn over each pixel
        colour = colours[top]
        if crease:
            rows, cols = np.indices(top.shape)
            on_line = (np.abs(v[top, rows, cols]) < 0.28) & (np.abs(u[top, rows, cols]) < 0.8)
            colour = np.where(on_line[..., None], (colour * crease).astype(np.uint8), colour)
        depth = (self.spec.height - z[top]).astype(np.float32)
        canvas.paint((y0, y1, x0, x1), hit, colour, cls, depth)

    def capsule(
        self,
        canvas: Canvas,
        p0: np.ndarray,
        p1: np.ndarray,
        radius: float,
        colour: np.ndarray,
        cls: int,
    ) -> None:
        """A rod from world point p0 to p1 (x, y, z), `radius` metres thick; depth varies along
        it."""
        a, b = self.project(p0[:2], p0[2]), self.project(p1[:2], p1[2])
        r = max(radius * self.scale(float(max(p0[2], p1[2]))), 0.7)
        lo, hi = np.minimum(a, b) - r - 1, np.maximum(a, b) + r + 1
        x0, x1 = max(0, int(lo[0])), min(self.size, int(hi[0]) + 2)
        y0, y1 = max(0, int(lo[1])), min(self.size, int(hi[1]) + 2)
        if x0 >= x1 or y0 >= y1:
            return
        box = (y0, y1, x0, x1)
        dx, dy = self.offsets(box, a)
        seg = b - a
        t = np.clip((dx * seg[0] + dy * seg[1]) / max(float(seg @ seg), 1e-9), 0.0, 1.0)
        inside = (dx - t * seg[0]) ** 2 + (dy - t * seg[1]) ** 2 <= r * r
        if inside.any():
            depth = self.spec.height - (p0[2] + t * (p1[2] - p0[2]))
            canvas.paint(box, inside, colour, cls, depth.astype(np.float32))


def tinted(colour: RGB | np.ndarray, tint: float) -> np.ndarray:
    return np.clip(np.asarray(colour, np.float32) * tint, 0, 255).astype(np.uint8)


def _mix(c1: RGB, c2: RGB, w: np.ndarray, tint: float) -> np.ndarray:
    """Per-pixel blend (h, w, 3) uint8: c1 where w = 0, c2 where w = 1."""
    a, b = np.asarray(c1, np.float32), np.asarray(c2, np.float32)
    out = (a + (b - a) * w[..., None]) * tint
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def table_texture(table: Table, x: np.ndarray, y: np.ndarray, tint: float) -> np.ndarray:
    """The table's colour at world points (x, y) (arrays of one shape) -> (..., 3) uint8."""
    s = table.scale
    if table.kind == "wood":
        t = y / s * 2.2 + 1.4 * np.sin(x * 9.0 + 0.8 * np.sin(y * 23.0))
        w = 0.5 + 0.5 * np.sin(t) + 0.08 * np.sin(x * 210.0 + y * 31.0)
    elif table.kind == "marble":
        n = np.sin(x * 13 + 2.1) + 0.6 * np.sin(y * 19 + x * 7 + 0.3) + 0.3 * np.sin((x + y) * 37)
        w = (1.0 - np.abs(np.sin((x * 3 + y) / s + 2.2 * n))) ** 4  # thin dark veins
    elif table.kind == "check":
        # Squares with soft edges (a camera blurs them), and the cloth's weave.
        w = 0.5 - 0.5 * np.tanh(1.5 * np.sin(np.pi * x / s) * np.sin(np.pi * y / s))
        w = w * 0.92 + 0.08 * (0.5 + 0.5 * np.sin(x * 400.0) * np.sin(y * 400.0))
    elif table.kind == "mat":
        w = 0.5 + 0.25 * np.sin(x * 150.0 + np.sin(y * 40.0)) * np.sin(y * 170.0)
    else:
        w = np.zeros_like(x)
    return _mix(table.colour, table.colour2, np.clip(w, 0.0, 1.0).astype(np.float32), tint)


@functools.lru_cache(maxsize=64)
def _table_canvas(instance_name: str, spec: CameraSpec, size: int) -> Canvas:
    view = View(spec, size)
    x, y = view.table_xy()
    rgb = table_texture(instance(instance_name).table, x, y, spec.tint)
    seg = np.full((size, size), TABLE, SEGMENTATION_DTYPE)
    depth = np.full((size, size), spec.height, np.float32)
    canvas = Canvas(rgb, seg, depth)
    for a in (canvas.rgb, canvas.seg, canvas.depth):
        a.setflags(write=False)  # shared: every episode copies it
    return canvas


def table_canvas(inst: Instance, view: View) -> Canvas:
    """A fresh canvas showing only the table (texture cached per instance, camera, size)."""
    return _table_canvas(inst.name, view.spec, view.size).copy()


def bowl_colours(
    bowl: Bowl, r: np.ndarray, angle: np.ndarray, rim: tuple[float, float], tint: float
) -> np.ndarray:
    """The glaze at relative positions (radius r in metres, angle in radians) of a bowl whose
    rim spans radii rim = (inner, outer): shaded inside, patterned on the rim."""
    inner, outer = rim
    base = np.asarray(bowl.colour, np.float32)
    shade = 1.0 - 0.25 * np.clip(r / inner, 0.0, 1.0) ** 2
    out = base * shade[..., None]
    on_rim = r >= inner
    width, mid = outer - inner, (inner + outer) / 2
    if bowl.rim == "solid":
        pattern = on_rim
    elif bowl.rim == "dots":
        n = 12
        arc = ((angle / (2 * np.pi) * n) % 1.0 - 0.5) * (2 * np.pi * mid / n)
        pattern = on_rim & (arc**2 + (r - mid) ** 2 <= (0.4 * width) ** 2)
    elif bowl.rim == "stripes":
        pattern = on_rim & (np.floor(angle / (2 * np.pi) * 16) % 2 == 0)
    elif bowl.rim == "checker":
        cells = np.floor(angle / (2 * np.pi) * 12) + (r >= mid)
        pattern = on_rim & (cells % 2 == 0)
    else:  # band: the outer half of the rim
        pattern = on_rim & (r >= mid)
        out[on_rim & (r < mid)] *= 0.7
    out[pattern] = np.asarray(bowl.rim_colour, np.float32)
    return np.clip(out * tint + 0.5, 0, 255).astype(np.uint8)


def draw_bowl(
    canvas: Canvas,
    view: View,
    bowl: Bowl,
    centre: np.ndarray,
    radii: tuple[float, float],
    rim_z: float,
    floor: tuple[float, float],
) -> None:
    """A bowl at table point `centre`: the interior (inner radius radii[0], depth from the floor
    profile floor = (height at the centre, height at the inner radius)) and the rim (out to
    radii[1], at height rim_z)."""
    c = view.project(centre, rim_z)
    s = view.scale(rim_z)
    box = view.box(c, radii[1] * s + 1)
    if box is None:
        return
    dx, dy = view.offsets(box, c)
    r = np.sqrt(dx * dx + dy * dy) / s
    inside = r <= radii[1]
    if not inside.any():
        return
    colour = bowl_colours(bowl, r, np.arctan2(dy, dx) + np.pi, radii, view.spec.tint)
    f0, f1 = floor
    height = np.where(r < radii[0], f0 + (f1 - f0) * (r / radii[0]) ** 2, rim_z)
    canvas.paint(box, inside, colour, BOWL, (view.spec.height - height).astype(np.float32))
