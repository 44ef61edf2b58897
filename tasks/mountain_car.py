"""Mountain car on a real hill: a wheeled MuJoCo car, gravity and contacts, one weak motor.

The hill's profile is the classic one, ``height = 0.45 sin(3x) + 0.55`` for
``x`` in [-1.2, 0.6] (Moore 1990; Gymnasium's ``MountainCar``), scaled by
:data:`METRES_PER_UNIT` into a heightfield. Positions and velocities that the
task reports are in the classic units (``x``, and ``x`` per second) so that the
paper's noise level (sigma 0.01) means the same thing. The motor's torque limit
is set so that the car cannot climb the steep part of the hill from rest: it
has to swing back and forth to build up energy.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import gymnasium as gym
import numpy as np
from dm_control import mjcf

from testbed.assets import asset_path
from testbed.env import PIXELS, MujocoEnv, check_fields, settings
from testbed.physics import Physics, load_mjcf

METRES_PER_UNIT = 2.0
MIN_POSITION, MAX_POSITION = -1.2, 0.6
VALLEY_POSITION = -math.pi / 6  # the minimum of sin(3x), about -0.524
GOAL_POSITION = 0.45
MAX_START_SPEED = 3.0  # units/s; faster starts can throw the car over the buffer stop
MAX_SPEED = 5.0  # units/s; the hill and motor cannot give more (checked in tests)
THROTTLE_LEFT, THROTTLE_RIGHT = 0, 1
GRAVITY = 9.81
_EXPERT_TURN_POSITION = -1.1  # the demonstrator swings back before the buffer stop at -1.2
_HILL_CENTRE_X = -0.3  # units; the heightfield spans this +- its half width
_HILL_HALF_WIDTH = 1.0  # units


def hill_height(x):
    """Height of the road, in units, at classic position ``x`` (an array or a float)."""
    return 0.45 * np.sin(3.0 * np.asarray(x)) + 0.55


def hill_slope(x):
    return 1.35 * np.cos(3.0 * np.asarray(x))


@dataclasses.dataclass
class MountainCarConfig:
    """Physical constants of the scene; the defaults are the calibrated task."""

    motor_gear: float = 0.17  # N m per unit of throttle on each wheel (about 0.53 g of thrust)
    frame_skip: int = 20  # 0.0015 s physics steps, so the agent acts every 0.03 s
    wall_clearance: float = 0.31  # m along the road, from the road point at x = -1.2 to the
    # buffer stop: the car's half-length (0.21 m) plus 0.1 m, because on this slope the
    # chassis centre sits 0.09 m above the road and so 0.11 m (along it) right of its contact;
    # the car stops with its centre just inside x >= -1.2

    def __post_init__(self):
        check_fields(self, positive=("motor_gear",), non_negative=("wall_clearance",),
                     counts={"frame_skip": 1})


class MountainCarPhysics(Physics):
    """Named accessors on the compiled scene."""

    def __init__(self, model):
        super().__init__(model)
        self._slide_x = model.jnt_qposadr[self.id("joint", "car/slide_x")]
        self._slide_z = model.jnt_qposadr[self.id("joint", "car/slide_z")]
        self._pitch = model.jnt_qposadr[self.id("joint", "car/pitch")]
        self._wheels = [model.jnt_qposadr[self.id("joint", f"car/{w}_wheel")]
                        for w in ("rear", "front")]
        self._wheel_dofs = [model.jnt_dofadr[self.id("joint", f"car/{w}_wheel")]
                            for w in ("rear", "front")]
        self._slide_x_dof = model.jnt_dofadr[self.id("joint", "car/slide_x")]
        self._slide_z_dof = model.jnt_dofadr[self.id("joint", "car/slide_z")]
        self._pitch_dof = model.jnt_dofadr[self.id("joint", "car/pitch")]
        self.wheel_geoms = [self.id("geom", f"car/{w}_wheel") for w in ("rear", "front")]
        self.hill_geom = self.id("geom", "hill")
        self.throttle = self.id("actuator", "car/throttle")
        self.wheel_radius = float(model.geom_size[self.wheel_geoms[0], 0])
        body = self.id("body", "car/rear_wheel")
        self.wheel_offset = np.array(model.body_pos[body][[0, 2]])  # rear wheel, chassis frame

    def car_position(self) -> float:
        return float(self.data.qpos[self._slide_x]) / METRES_PER_UNIT

    def car_velocity(self) -> float:
        return float(self.data.qvel[self._slide_x_dof]) / METRES_PER_UNIT

    def wheels_on_hill(self) -> int:
        """How many wheels touch the hill now (within the wheels' 3 mm contact margin)."""
        touching = set()
        for contact in self.data.contact[: self.data.ncon]:
            pair = {contact.geom1, contact.geom2}
            if self.hill_geom in pair:
                touching |= pair & set(self.wheel_geoms)
        return len(touching)

    def place_car(self, position: float, velocity: float) -> None:
        """Put the car at rest on the road at ``position``, then give it ``velocity`` along it."""
        x = position * METRES_PER_UNIT
        pitch = -math.atan(hill_slope(position))  # hinge about +y: positive is nose down
        z = -np.inf
        rotation = np.array([[math.cos(pitch), math.sin(pitch)],
                             [-math.sin(pitch), math.cos(pitch)]])
        for local in (self.wheel_offset, self.wheel_offset * [-1.0, 1.0]):  # rear, front
            offset = rotation @ local
            wx = x + offset[0]
            slope = float(hill_slope(wx / METRES_PER_UNIT))
            centre_z = (hill_height(wx / METRES_PER_UNIT) * METRES_PER_UNIT
                        + self.wheel_radius * math.hypot(1.0, slope) + 1e-3)
            z = max(z, centre_z - offset[1])
        qpos, qvel = self.data.qpos, self.data.qvel
        qpos[self._slide_x], qpos[self._slide_z], qpos[self._pitch] = x, z, pitch
        speed = velocity * METRES_PER_UNIT
        slope = float(hill_slope(position))
        qvel[self._slide_x_dof] = speed
        qvel[self._slide_z_dof] = speed * slope
        curvature = -9.0 * 0.45 * math.sin(3.0 * position) / METRES_PER_UNIT  # d(slope)/dx, 1/m
        qvel[self._pitch_dof] = -curvature / (1.0 + slope**2) * speed
        for dof in self._wheel_dofs:
            qvel[dof] = speed * math.hypot(1.0, slope) / self.wheel_radius


def hill_mesh(half_depth: float, base: float, columns: int = 96):
    """A closed, extruded mesh of the profile for drawing, in world metres.

    The heightfield is what the wheels touch, but llvmpipe draws a static mesh of a
    few hundred triangles about twice as fast; the heightfield sits in a hidden group.
    """
    xs = np.linspace(_HILL_CENTRE_X - _HILL_HALF_WIDTH, _HILL_CENTRE_X + _HILL_HALF_WIDTH,
                     columns)
    top = hill_height(xs) * METRES_PER_UNIT
    x = xs * METRES_PER_UNIT
    # four vertices per column: top front, top back, bottom front, bottom back
    bottom = np.full_like(x, -base)
    rings = [np.stack([x, np.full_like(x, y), z], axis=1)
             for y, z in ((-half_depth, top), (half_depth, top), (-half_depth, bottom),
                          (half_depth, bottom))]
    vertices = np.concatenate(rings)
    tf, tb, bf, bb = (np.arange(columns) + k * columns for k in range(4))
    faces = []
    for i in range(columns - 1):
        j = i + 1
        faces += [(tf[i], tf[j], tb[i]), (tb[i], tf[j], tb[j]),  # road, facing up
                  (bf[i], bf[j], tf[i]), (tf[i], bf[j], tf[j]),  # side facing the camera
                  (bb[i], tb[i], bb[j]), (tb[i], tb[j], bb[j]),  # far side
                  (bf[i], bb[i], bf[j]), (bb[i], bb[j], bf[j])]  # bottom
    for end in (0, columns - 1):  # the two ends
        faces += [(bf[end], tf[end], bb[end]), (tf[end], tb[end], bb[end])] if end == 0 else \
                 [(bf[end], bb[end], tf[end]), (tf[end], bb[end], tb[end])]
    return vertices, np.array(faces, dtype=np.int64)


def build_scene(config: MountainCarConfig) -> mjcf.RootElement:
    """The arena with its hill filled from :func:`hill_height`, and the car attached."""
    arena = load_mjcf(asset_path("mountain_car/arena.xml"))
    car = load_mjcf(asset_path("mountain_car/car.xml"))
    car.find("actuator", "throttle").gear = [config.motor_gear]
    hfield = arena.find("hfield", "hill")
    ncol = int(hfield.ncol)
    xs = np.linspace(_HILL_CENTRE_X - _HILL_HALF_WIDTH, _HILL_CENTRE_X + _HILL_HALF_WIDTH, ncol)
    heights = hill_height(xs)
    low, high = float(heights.min()), float(heights.max())
    # MuJoCo normalises elevation data to [0, 1]; the geom's z and the size restore metres.
    hfield.size = [_HILL_HALF_WIDTH * METRES_PER_UNIT, hfield.size[1],
                   (high - low) * METRES_PER_UNIT, hfield.size[3]]
    hfield.elevation = np.tile((heights - low) / (high - low), int(hfield.nrow))
    arena.find("geom", "hill").pos = [_HILL_CENTRE_X * METRES_PER_UNIT, 0, low * METRES_PER_UNIT]
    vertices, faces = hill_mesh(float(hfield.size[1]), float(hfield.size[3]))
    arena.asset.add("mesh", name="hill_visual", vertex=vertices.ravel(), face=faces.ravel())
    arena.worldbody.add("geom", name="hill_visual", type="mesh", mesh="hill_visual",
                        material="hill", contype=0, conaffinity=0)
    wall = arena.find("geom", "left_wall")
    slope = float(hill_slope(MIN_POSITION))
    along = np.array([-1.0, -slope]) / math.hypot(1.0, slope)  # up the road, leftwards
    normal = np.array([along[1], -along[0]])  # out of the ground
    road = np.array([MIN_POSITION, hill_height(MIN_POSITION)]) * METRES_PER_UNIT
    half_thickness, half_height = float(wall.size[0]), float(wall.size[2])
    centre = (road + along * (config.wall_clearance + half_thickness)
              + normal * (half_height - 0.1))  # 0.1 m of it below the road
    pitch = -math.atan(slope)
    wall.pos = [centre[0], 0, centre[1]]
    wall.quat = [math.cos(pitch / 2), 0, math.sin(pitch / 2), 0]
    flag = arena.find("body", "flag")
    flag.pos = [GOAL_POSITION * METRES_PER_UNIT, 0,
                hill_height(GOAL_POSITION) * METRES_PER_UNIT]
    arena.find("site", "car_mount").pos = [0, 0, 0]
    arena.find("site", "car_mount").attach(car)
    return arena


class MountainCarEnv(MujocoEnv):
    """The paper's mountain car (section 3.1) as physics: a two-wheeled car on a hill.

    ## Description
    A planar car with two wheels and one torque-limited motor rolls on a heightfield of the
    classic ``0.45 sin(3x) + 0.55`` (2 m a unit), between a buffer stop at ``x = -1.2`` and
    the flag at ``x = 0.45``. Only its motor, gravity and contacts move it. It is
    underactuated: from rest in the valley full throttle right stalls at ``x ≈ -0.16``, and
    one swing (left 20 to 40 steps, then right) reaches the flag within 90 steps from every
    start in [-0.6, -0.4].

    ## Action Space
    ``Discrete(2)``: 0 throttle left, 1 throttle right (the paper's two policies). With
    ``continuous=True``, ``Box(-1, 1, (1,))``: the throttle. An action is held for 20
    physics steps of 1.5 ms (30 ms).

    ## Observation Space
    ``obs_mode="noisy_position"`` (the default, the paper's POMDP): ``Box((1,))``, the
    position plus Gaussian noise of std ``position_noise`` (0.01). ``"state"``:
    ``Box((2,))``, position and velocity. ``"pixels"``: ``Box(0, 255, (H, W, 3), uint8)``, a
    side view of ``image_size`` (64).

    ## Rewards
    -1 a step.

    ## Starting State
    Position uniform in ``initial_position_range`` ([-0.6, -0.4]), velocity uniform in
    ``initial_velocity_range`` ((0, 0); [-3, 3] for ``MountainCarRandomVelocity-v1``).
    ``reset(options={"position": x, "velocity": v})`` sets them instead.

    ## Episode End
    Terminates at the flag (``x >= 0.45``); truncated after 200 steps (set at registration).
    ``info``: ``position``, ``velocity`` (the truth) and ``success``.

    ## Arguments
    ``obs_mode``, ``continuous``, ``position_noise``, ``initial_position_range``,
    ``initial_velocity_range``, ``render_mode`` (``"rgb_array"``), ``image_size``,
    ``render_size``, ``render_quality`` (``"fast"`` or ``"high"``) and ``config``, a
    :class:`MountainCarConfig` (or a dict of its fields) of the car and the hill.

    ## Version History
    - v1: the calibrated car (long and low, stiff contacts: about 90% of its energy kept per
      half swing).
    - v0: a short, high car that tipped on the slopes and lost 30% of its energy per half
      swing; no longer registered.
    """

    observation_modes = ("noisy_position", "state", PIXELS)
    observation_camera = "side"
    render_camera = "side"
    reset_options = ("position", "velocity")  # the start, instead of drawing it

    def __init__(self, obs_mode: str = "noisy_position", *, continuous: bool = False,
                 position_noise: float = 0.01, initial_position_range=(-0.6, -0.4),
                 initial_velocity_range=(0.0, 0.0), render_mode: str | None = None,
                 image_size=64, render_size=(240, 320), render_quality: str = "fast",
                 config: MountainCarConfig | None = None):
        config = settings(MountainCarConfig, config, "config")  # None: the calibrated task
        if not isinstance(continuous, (bool, np.bool_)):  # "False" from a command line is truthy
            raise ValueError(f"continuous must be True or False, got {continuous!r}")
        continuous = bool(continuous)
        if not (isinstance(position_noise, numbers.Real) and not isinstance(position_noise, bool)
                and math.isfinite(position_noise) and position_noise >= 0):
            raise ValueError(f"position_noise must be a finite number >= 0, got {position_noise!r}")
        self.initial_position_range = _interval(initial_position_range, "initial_position_range",
                                                (MIN_POSITION, GOAL_POSITION))
        if self.initial_position_range[1] >= GOAL_POSITION:
            raise ValueError(f"initial_position_range must end short of the flag at "
                             f"{GOAL_POSITION}, got {initial_position_range!r}")
        self.initial_velocity_range = _interval(initial_velocity_range, "initial_velocity_range",
                                                (-MAX_START_SPEED, MAX_START_SPEED))
        self.continuous = bool(continuous)
        self.position_noise = float(position_noise)
        self.config = config
        physics = MountainCarPhysics.from_mjcf(build_scene(config))
        super().__init__(physics, frame_skip=config.frame_skip, obs_mode=obs_mode,
                         render_mode=render_mode, image_size=image_size,
                         render_size=render_size, render_quality=render_quality)
        self.action_space = (gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32) if continuous
                             else gym.spaces.Discrete(2))
        self.action_labels = None if continuous else ("left", "right")

    def _task_observation_space(self, mode):
        if mode == "noisy_position":
            return gym.spaces.Box(-np.inf, np.inf, (1,), dtype=np.float32)
        return gym.spaces.Box(np.array([MIN_POSITION, -MAX_SPEED], dtype=np.float32),
                              np.array([MAX_POSITION, MAX_SPEED], dtype=np.float32),
                              dtype=np.float32)

    def _task_observation(self, mode):
        position = self.physics.car_position()
        if mode == "noisy_position":
            noisy = position + self.position_noise * self.np_random.standard_normal()
            return np.array([noisy], dtype=np.float32)
        return np.array([position, self.physics.car_velocity()], dtype=np.float32)

    def _task_check_options(self, options):
        # a start at the flag would be a success before the first step: the goal is left open
        for name, bounds, closing in (("position", (MIN_POSITION, GOAL_POSITION), ")"),
                                      ("velocity", (-MAX_START_SPEED, MAX_START_SPEED), "]")):
            if name in options:
                value = options[name]
                inside = (isinstance(value, numbers.Real) and not isinstance(value, bool)
                          and bounds[0] <= value <= bounds[1]  # NaN fails this too
                          and (closing == "]" or value < bounds[1]))
                if not inside:
                    raise ValueError(f"reset option {name} must be a number in "
                                     f"[{bounds[0]}, {bounds[1]}{closing}, got {value!r}")

    def _task_reset(self, options):
        low, high = self.initial_position_range
        position = float(options.get("position", self.np_random.uniform(low, high)))
        low, high = self.initial_velocity_range
        velocity = float(options.get("velocity", self.np_random.uniform(low, high)
                                     if high > low else low))
        self.physics.place_car(position, velocity)

    def _task_apply_action(self, action):
        if self.continuous:
            throttle = float(np.asarray(action).reshape(-1)[0])
        else:
            throttle = 1.0 if int(action) == THROTTLE_RIGHT else -1.0
        self.physics.data.ctrl[self.physics.throttle] = throttle

    def _task_reward(self):
        return -1.0, self.physics.car_position() >= GOAL_POSITION

    def _task_info(self) -> dict[str, Any]:
        position = self.physics.car_position()
        return {"position": position, "velocity": self.physics.car_velocity(),
                "success": position >= GOAL_POSITION}

    def expert_action(self):
        """Energy pumping: throttle along the motion, but turn before hitting the buffer stop.

        It reads the true position and velocity: the demonstrator is privileged.
        """
        position, velocity = self.physics.car_position(), self.physics.car_velocity()
        right = velocity > 0.0 if abs(velocity) > 1e-3 else hill_slope(position) < 0.0
        if not right:
            rise = (velocity * METRES_PER_UNIT) ** 2 / (2 * GRAVITY) / METRES_PER_UNIT
            right = hill_height(position) + rise > hill_height(_EXPERT_TURN_POSITION)
        if self.continuous:
            return np.array([1.0 if right else -1.0], dtype=np.float32)
        return THROTTLE_RIGHT if right else THROTTLE_LEFT


def _interval(value, name: str, bounds: tuple[float, float]) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a (low, high) pair of numbers, got {value!r}") from error
    if not (bounds[0] <= low <= high <= bounds[1]):
        raise ValueError(f"{name} must satisfy {bounds[0]} <= low <= high <= {bounds[1]}, "
                         f"got {value!r}")
    return low, high
