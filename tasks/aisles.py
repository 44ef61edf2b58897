"""The warehouse's layouts, apart from the scene: how many aisles, how long and wide, where
the clutter stands, drawn from a generator, and whether the robot can drive one.

Geometry only (numbers, no MuJoCo), as :mod:`tasks.tracks` is for racing: the hall's fixed
pools of rack rows, modules and clutter bound what a layout may ask for.
"""

from __future__ import annotations

import dataclasses
import numbers

import numpy as np

MODULE_LENGTH, RACK_DEPTH, RACK_HEIGHT = 2.0, 0.8, 2.0  # metres
MAX_ROWS, MAX_MODULES, MAX_CLUTTER = 6, 6, 6
ROBOT_RADIUS = 0.36  # m: the base's footprint, for drivable layouts


@dataclasses.dataclass(frozen=True)
class LayoutRanges:
    aisles: tuple[int, int] = (3, 5)
    modules: tuple[int, int] = (4, 6)  # rack modules of 2 m per row: aisles 8 to 12 m long
    aisle_width: tuple[float, float] = (1.8, 2.4)
    cross_aisle: float = 2.5  # free floor between the rack ends and the end walls
    clutter: tuple[int, int] = (2, MAX_CLUTTER)

    def __post_init__(self):
        """Refuse ranges the scene's fixed pools of rack rows, modules and clutter cannot
        build (a layout beyond them would lose racks silently)."""
        for name in ("aisles", "modules", "aisle_width", "clutter"):
            pair = getattr(self, name)
            if not (isinstance(pair, tuple) and len(pair) == 2 and all(
                    isinstance(x, numbers.Real) and not isinstance(x, bool) for x in pair)):
                raise ValueError(f"layout {name} must be a (low, high) pair of numbers, "
                                 f"got {pair!r}")
        for name in ("aisles", "modules", "clutter"):
            if not all(isinstance(x, (int, np.integer)) for x in getattr(self, name)):
                raise ValueError(f"layout {name} must be whole numbers, got {getattr(self, name)}")
        if not isinstance(self.cross_aisle, numbers.Real) or isinstance(self.cross_aisle, bool):
            raise ValueError(f"layout cross_aisle must be a number of metres, "
                             f"got {self.cross_aisle!r}")
        for name, least, most in (("aisles", 1, MAX_ROWS - 1), ("modules", 1, MAX_MODULES),
                                  ("clutter", 0, MAX_CLUTTER)):
            low, high = getattr(self, name)
            if not least <= low <= high <= most:
                raise ValueError(f"layout {name} must be (low, high) with {least} <= low <= "
                                 f"high <= {most} (the scene's pool), got {(low, high)}")
        narrowest = 2 * ROBOT_RADIUS + 0.4  # as layout_problems: the robot and a box beside it
        if not narrowest <= self.aisle_width[0] <= self.aisle_width[1]:
            raise ValueError(f"layout aisle_width must be (low, high) metres with "
                             f"{narrowest:.2f} <= low <= high (narrower aisles are no layout the "
                             f"robot can drive), got {self.aisle_width}")
        if self.cross_aisle < 0:
            raise ValueError(f"layout cross_aisle must be >= 0 metres, got {self.cross_aisle}")


@dataclasses.dataclass(frozen=True)
class Layout:
    aisles: int
    modules: int
    aisle_width: float
    row_y: np.ndarray  # (aisles + 1,) centre of each rack row
    half_length: float  # racks span x in [-half_length, half_length]
    walls: tuple[float, float, float, float]  # x_min, x_max, y_min, y_max (inner faces)
    clutter: np.ndarray  # (k, 5): x, y, half x, half y, half z of each obstacle

    @property
    def aisle_y(self) -> np.ndarray:
        return 0.5 * (self.row_y[:-1] + self.row_y[1:])

    def aisle_of(self, x: float, y: float) -> tuple[int, float]:
        """(aisle index or -1 outside the aisles, signed distance to its centreline)."""
        index = int(np.argmin(np.abs(self.aisle_y - y)))
        offset = y - float(self.aisle_y[index])
        inside = abs(x) <= self.half_length and abs(offset) <= 0.5 * self.aisle_width
        return (index if inside else -1), offset


def draw_layout(rng: np.random.Generator, ranges: LayoutRanges = LayoutRanges()) -> Layout:
    aisles = int(rng.integers(ranges.aisles[0], ranges.aisles[1] + 1))
    modules = int(rng.integers(ranges.modules[0], ranges.modules[1] + 1))
    width = float(rng.uniform(*ranges.aisle_width))
    pitch = RACK_DEPTH + width
    row_y = (np.arange(aisles + 1) - aisles / 2) * pitch
    half_length = modules * MODULE_LENGTH / 2
    walls = (-half_length - ranges.cross_aisle, half_length + ranges.cross_aisle,
             row_y[0] - RACK_DEPTH / 2 - ranges.cross_aisle,
             row_y[-1] + RACK_DEPTH / 2 + ranges.cross_aisle)
    clutter = []
    for k in range(int(rng.integers(ranges.clutter[0], ranges.clutter[1] + 1))):
        if k % 2 == 0:  # a box against a rack face, leaving the aisle centre free
            aisle = int(rng.integers(aisles))
            side = rng.choice([-1.0, 1.0])
            half = rng.uniform([0.15, 0.12, 0.15], [0.35, 0.2, 0.4])
            face = 0.5 * (row_y[aisle] + row_y[aisle + 1]) + side * (width / 2 - half[1])
            x = rng.uniform(-half_length + 0.5, half_length - 0.5)
            clutter.append([x, face, *half])
        else:  # a pallet along an end wall
            end = rng.choice([-1.0, 1.0])
            half = np.array([0.4, 0.6, 0.07])
            x = end * (half_length + ranges.cross_aisle - half[0] - 0.05)
            y = rng.uniform(walls[2] + 0.7, walls[3] - 0.7)
            clutter.append([x, y, *half])
    return Layout(aisles, modules, width, row_y, half_length, walls, np.array(clutter))


def layout_problems(layout: Layout, robot_radius: float = ROBOT_RADIUS) -> list[str]:
    """Why a layout is not drivable: every aisle centreline and cross aisle must be free."""
    problems = []
    for (x, y, hx, hy, _) in layout.clutter:
        for centre in layout.aisle_y:
            if abs(y - centre) < hy + robot_radius and abs(x) < layout.half_length + hx:
                problems.append(f"clutter at ({x:.1f}, {y:.1f}) blocks the aisle at y={centre:.1f}")
        if abs(x) < layout.half_length + hx and min(abs(layout.row_y - y)) < RACK_DEPTH / 2 + hy:
            problems.append(f"clutter at ({x:.1f}, {y:.1f}) overlaps a rack")
    if layout.aisle_width < 2 * robot_radius + 0.4:
        problems.append(f"aisles of {layout.aisle_width:.2f} m are too narrow")
    return problems
