"""A warehouse with shelving aisles and a wheeled robot carrying a camera (paper, section 3.3).

The hall is compiled once with room for the largest layout; every reset draws a
layout from ``np_random`` (number of aisles, their length and width, rack and box
colours, clutter) and moves the rack modules, collision boxes and clutter into
place, hiding the unused ones under the floor. A rack module is two meshes (frame
and shelves; the boxes on them), so the camera sees varied scenes for few geoms.
The robot is a differential-drive base of youBot size: (linear, angular) velocity
commands, held for 0.1 s, become wheel speeds for two velocity servos.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from dm_control import mjcf

from tasks.aisles import (  # noqa: F401  (the layout's names, as the task's)
    MAX_CLUTTER,
    MAX_MODULES,
    MAX_ROWS,
    MODULE_LENGTH,
    RACK_DEPTH,
    RACK_HEIGHT,
    ROBOT_RADIUS,
    Layout,
    LayoutRanges,
    draw_layout,
    layout_problems,
)
from testbed.assets import asset_path
from testbed.env import PIXELS, MujocoEnv, settings
from testbed.physics import GroundVehiclePhysics, load_mjcf

WHEEL_RADIUS, HALF_TRACK = 0.06, 0.215
MAX_LINEAR, MAX_ANGULAR = 0.8, 1.5  # m/s, rad/s (a youBot base tops out near 0.8 m/s)
#: The paper's three base policies as (linear, angular): straight, turn left, turn right.
PAPER_ACTIONS = np.array([[0.5, 0.0], [0.25, 0.8], [0.25, -0.8]], np.float32)
_HIDDEN = -50.0
_BOX_VARIANTS = 4
_RACK_COLOURS = np.array([[0.95, 0.45, 0.1], [0.15, 0.35, 0.8], [0.2, 0.6, 0.3],
                          [0.8, 0.15, 0.2], [0.55, 0.55, 0.6], [0.9, 0.8, 0.15]])
_BOX_COLOURS = np.array([[0.7, 0.55, 0.35], [0.6, 0.45, 0.3], [0.25, 0.45, 0.75],
                         [0.75, 0.3, 0.25], [0.35, 0.6, 0.35], [0.85, 0.85, 0.8]])


def _box_mesh(boxes) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of axis-aligned boxes, each (centre x, y, z, half x, y, z)."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    faces = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                      [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    vertices, triangles = [], []
    for index, box in enumerate(boxes):
        centre, half = np.asarray(box[:3]), np.asarray(box[3:])
        vertices.append(centre + corners * half)
        triangles.append(faces + 8 * index)
    return np.concatenate(vertices), np.concatenate(triangles)


def _frame_boxes():
    """Uprights and shelves of one rack module, centred on the floor below its middle."""
    post = 0.035
    hx, hy = MODULE_LENGTH / 2 - post, RACK_DEPTH / 2 - post
    boxes = [(sx * hx, sy * hy, RACK_HEIGHT / 2, post, post, RACK_HEIGHT / 2)
             for sx in (-1, 1) for sy in (-1, 1)]
    boxes += [(0.0, 0.0, z, MODULE_LENGTH / 2, RACK_DEPTH / 2, 0.02) for z in (0.12, 0.8, 1.45)]
    return boxes


def _shelf_boxes(rng: np.random.Generator):
    """A random load of boxes on the three shelves (a fixed set of variants, built once)."""
    boxes = []
    for shelf_top in (0.14, 0.82, 1.47):
        x = -MODULE_LENGTH / 2 + 0.08
        while True:
            half = rng.uniform([0.12, 0.2, 0.1], [0.3, 0.36, 0.28])
            if x + 2 * half[0] > MODULE_LENGTH / 2 - 0.08:
                break
            if rng.random() < 0.8:
                boxes.append((x + half[0], 0.0, shelf_top + half[2], *half))
            x += 2 * half[0] + rng.uniform(0.02, 0.2)
    return boxes


def build_scene() -> mjcf.RootElement:
    arena = load_mjcf(asset_path("warehouse/arena.xml"))
    robot = load_mjcf(asset_path("warehouse/robot.xml"))
    vertices, faces = _box_mesh(_frame_boxes())
    arena.asset.add("mesh", name="rack_frame", vertex=vertices.ravel(), face=faces.ravel())
    rng = np.random.default_rng(2024)  # the variants are part of the scene, not of an episode
    for variant in range(_BOX_VARIANTS):
        vertices, faces = _box_mesh(_shelf_boxes(rng))
        arena.asset.add("mesh", name=f"shelf_boxes_{variant}", vertex=vertices.ravel(),
                        face=faces.ravel())
    # hidden parts sit far under the floor: fix the extent, which scales the clipping planes
    arena.statistic.extent = 20.0
    arena.statistic.center = [0, 0, 1]
    arena.visual.map.znear = 0.0025  # 5 cm
    arena.visual.map.zfar = 3.0
    world = arena.worldbody
    for mesh in ["rack_frame"] + [f"shelf_boxes_{v}" for v in range(_BOX_VARIANTS)]:
        world.add("geom", name=f"proto_{mesh}", type="mesh", mesh=mesh, group=4, contype=0,
                  conaffinity=0, material="cardboard")
    for row in range(MAX_ROWS):
        for module in range(MAX_MODULES):
            name = f"rack_{row}_{module}"
            world.add("geom", name=f"{name}_frame", type="mesh", mesh="rack_frame",
                      material="rack", pos=[0, 0, _HIDDEN], contype=0, conaffinity=0)
            world.add("geom", name=f"{name}_boxes", type="mesh", mesh="shelf_boxes_0",
                      material="cardboard", pos=[0, 0, _HIDDEN], contype=0, conaffinity=0)
            world.add("geom", name=f"{name}_solid", type="box",
                      size=[MODULE_LENGTH / 2, RACK_DEPTH / 2, RACK_HEIGHT / 2],
                      pos=[0, 0, _HIDDEN], group=3, contype=1, conaffinity=2)
    for index in range(MAX_CLUTTER):
        world.add("geom", name=f"clutter_{index}", type="box", size=[0.2, 0.2, 0.2],
                  pos=[0, 0, _HIDDEN], material="cardboard", contype=1, conaffinity=2)
    for side in ("north", "south", "east", "west"):
        world.add("geom", name=f"wall_{side}", type="box", size=[1, 1, 1.5],
                  pos=[0, 0, _HIDDEN], material=f"wall_{side}", contype=1, conaffinity=2)
    world.attach(robot).add("freejoint", name="robot_root")
    return arena


class WarehousePhysics(GroundVehiclePhysics):
    root_joint = "robot/robot_root/"

    def __init__(self, model):
        super().__init__(model)
        # Racks, clutter and walls are world geoms moved per layout from where they were
        # compiled, 50 m under the floor; the mid-phase's bounding-volume tree of the world
        # body is built at compile time, so it would prune every robot-rack pair as far apart.
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
        self.wheels = [self.id("actuator", f"robot/{side}_wheel") for side in ("left", "right")]
        self.wheel_dofs = [model.jnt_dofadr[self.id("joint", f"robot/{side}_wheel")]
                           for side in ("left", "right")]
        self.robot_body = self.id("body", "robot/base")
        self.robot_geoms = {g for g in range(model.ngeom)
                            if model.body_rootid[model.geom_bodyid[g]]
                            == model.body_rootid[self.robot_body]}
        self.floor = self.id("geom", "floor")
        self.frames = np.array([[self.id("geom", f"rack_{r}_{m}_frame") for m in range(MAX_MODULES)]
                                for r in range(MAX_ROWS)])
        self.boxes = np.array([[self.id("geom", f"rack_{r}_{m}_boxes") for m in range(MAX_MODULES)]
                               for r in range(MAX_ROWS)])
        self.solids = np.array([[self.id("geom", f"rack_{r}_{m}_solid") for m in range(MAX_MODULES)]
                                for r in range(MAX_ROWS)])
        self.clutter = [self.id("geom", f"clutter_{i}") for i in range(MAX_CLUTTER)]
        self.walls = [self.id("geom", f"wall_{s}") for s in ("north", "south", "east", "west")]
        self.box_meshes = [self.id("mesh", f"shelf_boxes_{v}") for v in range(_BOX_VARIANTS)]
        # The compiler recentres each mesh and moves its geom to match: a module placed at
        # an origin puts its geom at origin + the offset read from a prototype at the origin.
        self.mesh_offsets = {}
        for mesh in ["rack_frame"] + [f"shelf_boxes_{v}" for v in range(_BOX_VARIANTS)]:
            proto = self.id("geom", f"proto_{mesh}")
            self.mesh_offsets[self.id("mesh", mesh)] = (model.geom_pos[proto].copy(),
                                                       model.geom_quat[proto].copy())

    def place_mesh_geom(self, geom: int, mesh: int, origin) -> None:
        offset, quat = self.mesh_offsets[mesh]
        self.model.geom_dataid[geom] = mesh
        self.model.geom_pos[geom] = np.asarray(origin) + offset
        self.model.geom_quat[geom] = quat

    def collisions(self) -> int:
        """Contacts between the robot and anything but the floor."""
        count = 0
        for contact in self.data.contact[: self.data.ncon]:
            pair = (contact.geom1, contact.geom2)
            mine = [g in self.robot_geoms for g in pair]
            if mine[0] != mine[1] and self.floor not in pair:
                count += 1
        return count


class WarehouseEnv(MujocoEnv):
    """The paper's robot navigation (section 3.3): a camera robot in a random warehouse.

    ## Description
    Each reset lays out 3 to 5 aisles of 8 to 12 m, 1.8 to 2.4 m wide, between rows of
    loaded shelving racks, with cross aisles, four walls of different colours and clutter,
    all drawn from ``np_random``. A youBot-sized differential-drive robot carries a forward
    RGB camera at 0.4 m. :meth:`push` shoves it mid-episode (the paper's recovery test).

    ## Action Space
    ``action_set="continuous"``: ``Box(2)``, linear speed in [-0.8, 0.8] m/s and angular in
    [-1.5, 1.5] rad/s, held for 0.1 s (10 Hz, as the paper's robot). ``"paper"``:
    ``Discrete(3)``, straight, left, right (:data:`PAPER_ACTIONS`).

    ## Observation Space
    ``obs_mode="pixels"`` (the default): ``Box(0, 255, (64, 64, 3), uint8)``, the robot's
    camera (fovy 60). ``"rgbd"``: a ``Dict`` of those pixels and ``depth`` (H, W) in metres.
    ``"state"``: ``Box((7,))``, the fields of :attr:`STATE_FIELDS`.

    ## Rewards
    None by default (0 every step: the agent acts on its preferences). ``reward="centred"``
    pays forward speed times centredness in an aisle, minus collisions, for baselines.

    ## Starting State
    In a random aisle, within the middle 60% of its length, facing along it one way or the
    other (drawn);
    ``reset(options={"aisle": i})`` starts in aisle ``i`` of a layout that has it.

    ## Episode End
    Never terminates; truncated after 1,000 steps (set at registration). ``info``: ``x``,
    ``y``, ``yaw``, ``aisle`` (-1 outside), ``aisle_offset``, ``forward_speed``,
    ``yaw_rate``, ``collisions``.

    ## Arguments
    ``obs_mode``, ``action_set``, ``reward``, ``render_mode`` (``"rgb_array"``),
    ``image_size``, ``render_size``, ``render_quality`` and ``layout``, a
    :class:`LayoutRanges` (or a dict of its fields) of the hall's random layout.

    ## Version History
    - v0: the first and current version (since 2026-12-21 the racks and clutter collide
      with the robot).
    """

    observation_modes = (PIXELS, "state", "rgbd")
    observation_camera = "robot/eye"
    render_camera = "overview"
    reset_options = ("aisle",)  # the aisle to start in, instead of drawing it
    STATE_FIELDS = ("x", "y", "cos_yaw", "sin_yaw", "forward_speed", "yaw_rate",
                    "aisle_offset")
    REWARDS = ("none", "centred")

    def __init__(self, obs_mode: str = PIXELS, *, action_set: str = "continuous",
                 reward: str = "none", render_mode: str | None = None, image_size=64,
                 render_size=(240, 320), render_quality: str = "fast",
                 layout: LayoutRanges | None = None):
        if action_set not in ("continuous", "paper"):
            raise ValueError(f"action_set must be 'continuous' or 'paper', got {action_set!r}")
        if reward not in self.REWARDS:
            raise ValueError(f"reward must be one of {self.REWARDS}, got {reward!r}")
        self.ranges = settings(LayoutRanges, layout, "layout")
        self.action_set, self.reward_kind = action_set, reward
        physics = WarehousePhysics.from_mjcf(build_scene())
        super().__init__(physics, frame_skip=20, obs_mode=obs_mode, render_mode=render_mode,
                         image_size=image_size, render_size=render_size,
                         render_quality=render_quality)
        self.action_labels = ("straight", "left", "right") if action_set == "paper" else None
        self.action_space = (gym.spaces.Discrete(len(PAPER_ACTIONS)) if action_set == "paper"
                             else gym.spaces.Box(np.array([-MAX_LINEAR, -MAX_ANGULAR], np.float32),
                                                 np.array([MAX_LINEAR, MAX_ANGULAR], np.float32),
                                                 dtype=np.float32))
        self.layout: Layout | None = None
        self._expert_direction = 1.0
        self._collisions = 0

    # ----- the task's hooks ---------------------------------------------------------
    def _task_observation_space(self, mode):
        if mode == "rgbd":  # the paper's camera was RGB-D (it did not use the depth)
            return gym.spaces.Dict({
                "pixels": self._pixel_space(),
                "depth": gym.spaces.Box(0.0, np.inf, self.image_size, dtype=np.float32)})
        return gym.spaces.Box(-np.inf, np.inf, (len(self.STATE_FIELDS),), dtype=np.float32)

    def _task_observation(self, mode):
        if mode == "rgbd":
            return {"pixels": self.render_observation(), "depth": self.render_depth()}
        x, y, yaw = self.physics.pose()
        forward, _, yaw_rate = self.physics.planar_velocity()
        _, offset = self.layout.aisle_of(x, y)
        return np.array([x, y, math.cos(yaw), math.sin(yaw), forward, yaw_rate, offset],
                        dtype=np.float32)

    def _task_check_options(self, options):
        aisle = options.get("aisle")
        fewest, most = self.ranges.aisles
        if aisle is not None and (isinstance(aisle, bool) or not isinstance(
                aisle, (int, np.integer)) or not 0 <= aisle < most):
            raise ValueError(f"reset option aisle must be an aisle index, 0 to {most - 1} "
                             f"(layouts have {fewest} to {most} aisles; asking for one of "
                             f"{fewest} or more draws a layout that has it), got {aisle!r}")

    def _task_reset(self, options):
        aisle = options.get("aisle")
        for _ in range(100):  # a layout with the asked-for aisle: the draw given that it has one
            layout = draw_layout(self.np_random, self.ranges)
            if not layout_problems(layout) and (aisle is None or aisle < layout.aisles):
                break
        else:
            wanted = "" if aisle is None else f" with an aisle {aisle}"
            raise RuntimeError(f"no drivable layout{wanted} in 100 draws from {self.ranges}")
        self.layout = layout
        self._build(layout)
        aisle = int(self.np_random.integers(layout.aisles) if aisle is None else aisle)
        direction = 1.0 if self.np_random.random() < 0.5 else -1.0
        x = float(self.np_random.uniform(-0.6, 0.6) * layout.half_length)
        self.physics.place(x, float(layout.aisle_y[aisle]), 0.0 if direction > 0 else math.pi)
        self._expert_direction = direction
        self._collisions = 0

    def _build(self, layout: Layout) -> None:
        """Move rack modules, collision boxes, clutter and walls to ``layout``; hide the rest."""
        physics, model, rng = self.physics, self.physics.model, self.np_random
        frame_mesh = physics.id("mesh", "rack_frame")
        for row in range(MAX_ROWS):
            colour = _RACK_COLOURS[rng.integers(len(_RACK_COLOURS))]
            for module in range(MAX_MODULES):
                used = row <= layout.aisles and module < layout.modules
                x = -layout.half_length + (module + 0.5) * MODULE_LENGTH
                origin = (x, layout.row_y[row], 0.0) if used else (0.0, 0.0, _HIDDEN)
                frame, boxes = physics.frames[row, module], physics.boxes[row, module]
                physics.place_mesh_geom(frame, frame_mesh, origin)
                variant = physics.box_meshes[rng.integers(_BOX_VARIANTS)]
                physics.place_mesh_geom(boxes, variant, origin)
                model.geom_group[[frame, boxes]] = 0 if used else 4
                model.geom_rgba[frame, :3] = colour
                model.geom_rgba[boxes, :3] = _BOX_COLOURS[rng.integers(len(_BOX_COLOURS))]
                model.geom_pos[physics.solids[row, module]] = (
                    (x, layout.row_y[row], RACK_HEIGHT / 2) if used else (0.0, 0.0, _HIDDEN))
        for index, geom in enumerate(physics.clutter):
            if index < len(layout.clutter):
                x, y, hx, hy, hz = layout.clutter[index]
                self._place_box(geom, (x, y, hz), (hx, hy, hz))
                model.geom_group[geom] = 0
            else:
                self._place_box(geom, (0.0, 0.0, _HIDDEN), (0.2, 0.2, 0.2))
                model.geom_group[geom] = 4
        x0, x1, y0, y1 = layout.walls
        thickness, height = 0.1, 1.5
        half_x, half_y = (x1 - x0) / 2 + thickness, (y1 - y0) / 2 + thickness
        centre_x, centre_y = (x0 + x1) / 2, (y0 + y1) / 2
        for geom, pos, size in zip(physics.walls, (
                (centre_x, y1 + thickness, height), (centre_x, y0 - thickness, height),
                (x1 + thickness, centre_y, height), (x0 - thickness, centre_y, height)), (
                (half_x, thickness, height), (half_x, thickness, height),
                (thickness, half_y, height), (thickness, half_y, height)), strict=True):
            self._place_box(geom, pos, size)

    def _place_box(self, geom: int, pos, size) -> None:
        """Move and resize a box geom, with the bounds the collision broadphase uses."""
        model = self.physics.model
        model.geom_pos[geom] = pos
        model.geom_size[geom] = size
        model.geom_rbound[geom] = float(np.linalg.norm(size))
        model.geom_aabb[geom] = (0.0, 0.0, 0.0, *size)

    def _task_apply_action(self, action):
        if self.action_set == "paper":
            action = PAPER_ACTIONS[int(action)]
        linear, angular = (float(v) for v in np.asarray(action, np.float64).reshape(2))
        left = (linear - angular * HALF_TRACK) / WHEEL_RADIUS
        right = (linear + angular * HALF_TRACK) / WHEEL_RADIUS
        self.physics.data.ctrl[self.physics.wheels] = (left, right)

    def _task_reward(self):
        collisions = self.physics.collisions()
        self._collisions = collisions
        if self.reward_kind == "none":
            return 0.0, False
        x, y, yaw = self.physics.pose()
        aisle, offset = self.layout.aisle_of(x, y)
        forward, _, _ = self.physics.planar_velocity()
        centred = max(0.0, 1.0 - abs(offset) / (0.5 * self.layout.aisle_width)) if aisle >= 0 \
            else 0.0
        return max(forward, 0.0) / MAX_LINEAR * centred - 1.0 * bool(collisions), False

    def _task_info(self) -> dict[str, Any]:
        x, y, yaw = self.physics.pose()
        aisle, offset = self.layout.aisle_of(x, y)
        forward, _, yaw_rate = self.physics.planar_velocity()
        return {"x": x, "y": y, "yaw": yaw, "aisle": aisle, "aisle_offset": offset,
                "forward_speed": forward, "yaw_rate": yaw_rate,
                "collisions": self._collisions,
                "success": aisle >= 0 and abs(offset) < 0.25}

    # ----- the push, and the demonstrator -------------------------------------------------
    def push(self, velocity=(0.0, 0.0), displacement=(0.0, 0.0, 0.0)) -> None:
        """Shove the robot: add a world-frame ``velocity`` (m/s) to its base, and/or move it by
        ``displacement`` (dx, dy in m, dyaw in rad). The only way, besides its wheels, that
        anything moves the robot."""
        velocity, displacement = np.asarray(velocity, float), np.asarray(displacement, float)
        if velocity.shape != (2,) or displacement.shape != (3,) or not (
                np.isfinite(velocity).all() and np.isfinite(displacement).all()):
            raise ValueError("push takes a finite velocity (vx, vy) and displacement "
                             f"(dx, dy, dyaw); got {velocity.tolist()}, {displacement.tolist()}")
        physics = self.physics
        x, y, yaw = physics.pose()
        physics.place(x + displacement[0], y + displacement[1], yaw + displacement[2])
        physics.data.qvel[physics.root_dof:physics.root_dof + 2] += velocity
        physics.forward()

    def expert_action(self, noise: float = 0.0, rng: np.random.Generator | None = None):
        """Drive along the nearest aisle's centre at 0.5 m/s; turn round past its ends.

        Privileged (reads the true pose). ``noise`` adds Gaussian noise of that std (in
        m/s and rad/s) from ``rng`` (default: the env's own seeded generator).
        """
        x, y, yaw = self.physics.pose()
        layout = self.layout
        centre = float(layout.aisle_y[int(np.argmin(np.abs(layout.aisle_y - y)))])
        # turn round in the cross aisle, clear of the rack ends (a discrete turn sweeps 0.6 m
        # sideways), short of the pallets along the end walls
        cross_aisle = layout.walls[1] - layout.half_length
        turn_at = layout.half_length + max(-0.3, min(0.7, cross_aisle - 1.8))
        if x * self._expert_direction > turn_at:
            self._expert_direction = -self._expert_direction
        direction = self._expert_direction
        heading = 0.0 if direction > 0 else math.pi
        # steer back to the centreline: aim at a point 1 m ahead on it
        target = heading + math.atan(-(y - centre)) * direction
        error = math.remainder(target - yaw, 2 * math.pi)
        angular = float(np.clip(3.0 * error, -MAX_ANGULAR, MAX_ANGULAR))
        linear = 0.5 if abs(error) < 0.3 else 0.0
        if noise > 0:
            rng = rng if rng is not None else self.np_random  # seeded with the env
            linear += noise * rng.standard_normal()
            angular += noise * rng.standard_normal()
        command = np.array([np.clip(linear, -MAX_LINEAR, MAX_LINEAR),
                            np.clip(angular, -MAX_ANGULAR, MAX_ANGULAR)], np.float32)
        if self.action_set == "continuous":
            return command
        return int(np.argmin(np.linalg.norm(PAPER_ACTIONS - command, axis=1)))
