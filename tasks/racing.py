"""Top-down racing on a random closed track: the MuJoCo counterpart of Gymnasium's CarRacing.

The car is a real vehicle (free chassis, four wheels on contacts, front-wheel
steering, rear-wheel drive, brakes as wheel damping). The road is drawn as four
meshes whose vertices are rewritten at every reset; the reward and the on-road
test read the track's numpy arrays (:mod:`tasks.tracks`), never the pixels.
Reward and episode follow CarRacing-v3: +1000/N for each newly visited tile,
-0.1 a step, the lap completes when the car is back on the first tile with more
than 95% of the tiles visited, and leaving the playfield costs 100 and ends it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from dm_control import mjcf

from tasks.tracks import Track, TrackConfig, generate_track
from testbed.assets import asset_path
from testbed.env import PIXELS, MujocoEnv, check_fields, settings
from testbed.physics import GroundVehiclePhysics, load_mjcf

#: The paper's three base policies (section 3.2): forward, left, right as (steer, gas, brake).
PAPER_ACTIONS = np.array([[0.0, 0.5, 0.0], [-1.0, 0.25, 0.0], [1.0, 0.25, 0.0]], np.float32)
#: CarRacing's five discrete actions: nothing, left, right, gas, brake.
CARRACING_ACTIONS = np.array([[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0],
                              [0.0, 1.0, 0.0], [0.0, 0.0, 0.8]], np.float32)
ACTION_SETS = {"continuous": None, "paper": PAPER_ACTIONS, "carracing": CARRACING_ACTIONS}
ACTION_LABELS = {"paper": ("forward", "left", "right"),
                 "carracing": ("nothing", "left", "right", "gas", "brake")}
LAP_COMPLETE_PERCENT = 0.95
WHEELS = ("front_left", "front_right", "rear_left", "rear_right")
_ROAD_MESHES = {"road_light": "road", "road_dark": "road_dark", "kerb_red": "kerb_red",
                "kerb_white": "kerb_white"}  # mesh: material
_BRAKE_BIAS = np.array([1.0, 1.0, 0.4, 0.4])  # front-heavy, as in real cars: locked rear
# wheels spin the car
_HIDDEN_Z = -5.0  # unused mesh quads collapse to a point under the grass
MAX_STEER_JOINT = math.radians(26)  # the steering hinges' range in assets/racing/car.xml


@dataclasses.dataclass(frozen=True)
class CarConfig:
    """The drivetrain: calibrated so full gas tops out near 20 m/s on the road."""

    frame_skip: int = 4  # 0.005 s physics steps: the agent acts at 50 Hz, as CarRacing
    max_steer: float = 0.45  # rad at the front wheels for |steer| = 1
    drive_torque: float = 6.0  # N m on each rear wheel at full gas
    wheel_damping: float = 0.015  # N m s / rad: drivetrain losses, sets the top speed
    grass_damping: float = 0.06  # N m s / rad on each wheel off the road
    brake_damping: float = 0.6  # N m s / rad on each wheel at full brake
    max_tiles: int = 400  # mesh capacity: tracks have about 250

    def __post_init__(self):
        check_fields(self, positive=("max_steer", "drive_torque"),
                     non_negative=("wheel_damping", "grass_damping", "brake_damping"),
                     counts={"frame_skip": 1, "max_tiles": 8})
        if self.max_steer > MAX_STEER_JOINT:
            raise ValueError(f"CarConfig.max_steer must be at most {MAX_STEER_JOINT:.4f} rad, "
                             f"the steering joints' range (26 degrees); got {self.max_steer!r}")


def build_scene(car: CarConfig, track: TrackConfig) -> mjcf.RootElement:
    """The arena, the car, and road meshes with room for ``max_tiles`` tiles."""
    arena = load_mjcf(asset_path("racing/arena.xml"))
    vehicle = load_mjcf(asset_path("racing/car.xml"))
    for name in ("drive_left", "drive_right"):
        vehicle.find("actuator", name).ctrlrange = [0.0, car.drive_torque]
    for name in ("steer_left", "steer_right"):
        vehicle.find("actuator", name).ctrlrange = [-car.max_steer, car.max_steer]
    size = track.playfield + 5.0
    # the third size is the spacing of the grid MuJoCo draws the plane with: coarse is fast
    arena.find("geom", "grass").size = [size, size, 10.0]
    arena.visual.map.zfar = 200.0
    vertices, faces = _checker_squares(size, 6.0)
    arena.asset.add("mesh", name="grass_squares", vertex=vertices.ravel(), face=faces.ravel())
    arena.worldbody.add("geom", name="grass_squares", type="mesh", mesh="grass_squares",
                        material="lawn_dark", contype=0, conaffinity=0)
    capacity = car.max_tiles
    for mesh in _ROAD_MESHES:
        quads = capacity if mesh.startswith("kerb") else capacity // 2 + 1
        # distinct points with volume, so the compiler accepts the mesh; reset overwrites them
        seed_points = np.random.default_rng(0).uniform(-1.0, 1.0, (4 * quads, 3))
        arena.asset.add("mesh", name=mesh, vertex=seed_points.ravel(), face=_quad_faces(quads),
                        inertia="shell")
        arena.worldbody.add("geom", name=mesh, type="mesh", mesh=mesh, material=_ROAD_MESHES[mesh],
                            contype=0, conaffinity=0)
    arena.worldbody.attach(vehicle).add("freejoint", name="car_root")
    return arena


def _checker_squares(half_size: float, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Every other ``cell``-sized square of the ground, as one flat mesh (cheaper than a
    texture under llvmpipe); a motion cue wherever the camera sees grass."""
    edges = np.arange(-half_size, half_size, cell)
    i, j = np.meshgrid(np.arange(len(edges)), np.arange(len(edges)), indexing="ij")
    pick = (i + j) % 2 == 0
    x0, y0 = edges[i[pick]], edges[j[pick]]
    corners = np.stack([np.stack([x0, y0], 1), np.stack([x0 + cell, y0], 1),
                        np.stack([x0 + cell, y0 + cell], 1), np.stack([x0, y0 + cell], 1)], 1)
    heights = np.full(corners.shape[:2] + (1,), 0.001)
    # a thin slab (the top face and a copy 1 mm lower) so the compiler sees a volume
    top = np.concatenate([corners, heights], axis=2).reshape(-1, 3)
    vertices = np.concatenate([top, top - [0.0, 0.0, 0.001]])
    faces = _quad_faces(len(corners)).reshape(-1, 3)
    return vertices, np.concatenate([faces, faces[:, ::-1] + len(top)])


def _quad_faces(quads: int) -> np.ndarray:
    base = 4 * np.arange(quads)[:, None]
    return (base + np.array([0, 1, 2, 0, 2, 3])).ravel()


class RacingPhysics(GroundVehiclePhysics):
    root_joint = "car/car_root/"

    def __init__(self, model):
        super().__init__(model)
        self.chassis = self.id("body", "car/chassis")
        self.wheel_dofs = np.array([model.jnt_dofadr[self.id("joint", f"car/{w}_wheel")]
                                    for w in WHEELS])
        self.wheel_geoms = np.array([self.id("geom", f"car/{w}_wheel") for w in WHEELS])
        self.wheel_bodies = np.array([self.id("body", f"car/{w}_wheel") for w in WHEELS])
        self.steer = [self.id("actuator", f"car/steer_{side}") for side in ("left", "right")]
        self.drive = [self.id("actuator", f"car/drive_{side}") for side in ("left", "right")]
        self.follow_camera = self.id("camera", "follow")
        model.cam_projection[:] = mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC
        self.meshes = {name: self.id("mesh", name) for name in _ROAD_MESHES}
        for name in _ROAD_MESHES:  # the road meshes are written in world coordinates
            geom = self.id("geom", name)
            model.geom_pos[geom] = 0.0
            model.geom_quat[geom] = (1.0, 0.0, 0.0, 0.0)

    def write_track(self, track: Track, kerb_width: float) -> None:
        """Fill the road meshes with ``track``'s tiles (in two shades) and corner kerbs."""
        left, right = track.edges()
        nxt = lambda a: np.roll(a, -1, axis=0)  # noqa: E731
        # (n, 4, 2), counter-clockwise seen from above
        quads = np.stack([right, nxt(right), nxt(left), left], axis=1)
        normal = (left - right) / np.linalg.norm(left - right, axis=1, keepdims=True)
        outer_left, outer_right = left + kerb_width * normal, right - kerb_width * normal
        kerb_left = np.stack([left, nxt(left), nxt(outer_left), outer_left], axis=1)
        kerb_right = np.stack([outer_right, nxt(outer_right), nxt(right), right], axis=1)
        index = np.arange(track.n_tiles)
        stripe = (index // 2) % 2 == 0
        kerbs = lambda pick: np.concatenate([kerb_left[pick], kerb_right[pick]])  # noqa: E731
        contents = {"road_light": (quads[index % 2 == 0], 0.002),
                    "road_dark": (quads[index % 2 == 1], 0.002),
                    "kerb_red": (kerbs(track.kerb & stripe), 0.003),
                    "kerb_white": (kerbs(track.kerb & ~stripe), 0.003)}
        model = self.model
        for name, (quad_xy, height) in contents.items():
            mesh = self.meshes[name]
            start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
            if 4 * len(quad_xy) > count:
                raise ValueError(f"a track of {track.n_tiles} tiles does not fit the road mesh "
                                 f"({count // 4} quads); raise CarConfig.max_tiles")
            vertices = np.zeros((count, 3))
            vertices[:, 2] = _HIDDEN_Z
            vertices[:4 * len(quad_xy), :2] = quad_xy.reshape(-1, 2)
            vertices[:4 * len(quad_xy), 2] = height
            model.mesh_vert[start:start + count] = vertices
            normals = slice(model.mesh_normaladr[mesh],
                            model.mesh_normaladr[mesh] + model.mesh_normalnum[mesh])
            model.mesh_normal[normals] = (0.0, 0.0, 1.0)


class RacingEnv(MujocoEnv):
    """CarRacing in MuJoCo (the paper's section 3.2): laps of a new random track each reset.

    ## Description
    Each reset draws a closed circuit by CarRacing's recipe (12 checkpoints around a 27 m
    circle, smoothed, cut into 0.6 m tiles 3 m wide; :mod:`tasks.tracks`). A four-wheeled
    MuJoCo car on contacts drives it: position-servoed front steering, rear-wheel drive,
    brakes as wheel damping, extra rolling loss on grass. A top-down camera follows the car.

    ## Action Space
    ``action_set="continuous"``: ``Box(3)``, steer in [-1, 1], gas in [0, 1], brake in
    [0, 1], as CarRacing. ``"paper"``: ``Discrete(3)``, forward, left, right
    (:data:`PAPER_ACTIONS`). ``"carracing"``: ``Discrete(5)``, CarRacing's nothing, left,
    right, gas, brake.

    ## Observation Space
    ``obs_mode="pixels"`` (the default): ``Box(0, 255, (96, 96, 3), uint8)``, top down, the
    car at the bottom centre pointing up, ``view_size`` (14) metres tall. ``"state"``:
    ``Box((9,))``, the fields of :attr:`STATE_FIELDS`.

    ## Rewards
    As CarRacing-v3: +1000/N for each newly visited tile of N, -0.1 a step, -100 for leaving
    the playfield.

    ## Starting State
    On the first tile, facing along the track, at rest; ``reset(options={"track": track})``
    drives a given :class:`tasks.tracks.Track` instead of a new one.

    ## Episode End
    Terminates when the car is back on the first tile with over 95% of the tiles visited
    (a lap), or off the playfield; truncated after 1,000 steps (set at registration).
    ``info``: ``on_road``, ``tile``, ``tiles_visited``, ``n_tiles``, ``lap_fraction``, ``x``,
    ``y``, ``yaw``, ``speed``, ``lateral_offset``, ``heading_error`` (yaw less the road's
    direction) and ``success`` (a lap completed).

    ## Arguments
    ``obs_mode``, ``action_set``, ``render_mode`` (``"rgb_array"``), ``image_size``,
    ``render_size``, ``render_quality``, ``view_size``, ``car`` (a :class:`CarConfig` or a
    dict of its fields) and ``track`` (a :class:`tasks.tracks.TrackConfig` or dict).

    ## Version History
    - v0: the first and current version.
    """

    observation_modes = (PIXELS, "state")
    observation_camera = "follow"
    render_camera = "follow"
    reset_options = ("track",)  # a Track to drive, instead of generating one
    #: What the state mode holds, in order.
    STATE_FIELDS = ("x", "y", "cos_yaw", "sin_yaw", "forward_speed", "lateral_speed",
                    "yaw_rate", "lateral_offset", "heading_error")

    def __init__(self, obs_mode: str = PIXELS, *, action_set: str = "continuous",
                 render_mode: str | None = None, image_size=96, render_size=(384, 384),
                 render_quality: str = "fast", view_size: float = 14.0,
                 car: CarConfig | None = None, track: TrackConfig | None = None):
        if action_set not in ACTION_SETS:
            raise ValueError(f"action_set must be one of {sorted(ACTION_SETS)}, got {action_set!r}")
        if not (isinstance(view_size, (int, float)) and 2.0 <= view_size <= 200.0):
            raise ValueError(f"view_size (metres across the frame) must be in [2, 200], "
                             f"got {view_size!r}")
        self.car_config = settings(CarConfig, car, "car")
        self.track_config = settings(TrackConfig, track, "track")
        self.action_set = action_set
        self.discrete_actions = ACTION_SETS[action_set]
        self.action_labels = ACTION_LABELS.get(action_set)
        self.view_size = float(view_size)
        physics = RacingPhysics.from_mjcf(build_scene(self.car_config, self.track_config))
        physics.model.cam_fovy[physics.follow_camera] = self.view_size
        super().__init__(physics, frame_skip=self.car_config.frame_skip, obs_mode=obs_mode,
                         render_mode=render_mode, image_size=image_size,
                         render_size=render_size, render_quality=render_quality)
        self.action_space = (gym.spaces.Box(np.array([-1, 0, 0], np.float32),
                                            np.array([1, 1, 1], np.float32), dtype=np.float32)
                             if self.discrete_actions is None
                             else gym.spaces.Discrete(len(self.discrete_actions)))
        self.track: Track | None = None
        self.visited = np.zeros(0, bool)
        self._tile, self._lateral = 0, 0.0
        self._lap_complete = False

    # ----- the task's hooks ---------------------------------------------------------
    def _task_observation_space(self, mode):
        return gym.spaces.Box(-np.inf, np.inf, (len(self.STATE_FIELDS),), dtype=np.float32)

    def _task_observation(self, mode):
        x, y, yaw = self.physics.pose()
        forward, lateral_speed, yaw_rate = self.physics.planar_velocity()
        return np.array([x, y, math.cos(yaw), math.sin(yaw), forward, lateral_speed, yaw_rate,
                         self._lateral, self._heading_error(yaw)], dtype=np.float32)

    def _heading_error(self, yaw: float) -> float:
        """The car's yaw less the road's direction at its tile, in [-pi, pi]."""
        return math.remainder(yaw - float(self.track.heading[self._tile]), 2 * math.pi)

    def _task_check_options(self, options):
        if "track" in options:
            self._check_track(options["track"], "reset option track")

    def _check_track(self, track, source: str) -> None:
        if not isinstance(track, Track):
            raise ValueError(f"{source} must be a Track (generate_track gives one), got "
                             f"{type(track).__name__}")
        if track.n_tiles > self.car_config.max_tiles:
            raise ValueError(f"{source} has {track.n_tiles} tiles; at most "
                             f"{self.car_config.max_tiles} fit (CarConfig.max_tiles)")

    def _task_reset(self, options):
        track = options.get("track") or generate_track(self.np_random, self.track_config)
        self._check_track(track, "the generated track")  # TrackConfig can ask for too many
        self.track = track
        self.physics.write_track(self.track, self.track_config.kerb_width)
        self._upload_road()
        start = self.track.centre[0]
        self.physics.place(float(start[0]), float(start[1]), float(self.track.heading[0]))
        self.visited = np.zeros(self.track.n_tiles, bool)
        self._tile, self._lateral = 0, 0.0
        self._lap_complete = False

    def _task_apply_action(self, action):
        if self.discrete_actions is not None:
            action = self.discrete_actions[int(action)]
        steer, gas, brake = (float(v) for v in np.asarray(action, np.float64).reshape(3))
        physics, car = self.physics, self.car_config
        physics.data.ctrl[physics.steer] = -steer * car.max_steer  # steer -1 turns left
        physics.data.ctrl[physics.drive] = gas * car.drive_torque
        _, lateral, _ = self.track.locate_points(physics.data.xpos[physics.wheel_bodies, :2])
        off_road = np.abs(lateral) > self.track.half_width
        physics.model.dof_damping[physics.wheel_dofs] = (
            car.wheel_damping + brake * car.brake_damping * _BRAKE_BIAS
            + car.grass_damping * off_road)

    def _task_reward(self):
        x, y, _ = self.physics.pose()
        self._tile, self._lateral, _ = self.track.locate((x, y))
        reward = -0.1
        if self.on_road and not self.visited[self._tile]:
            self.visited[self._tile] = True
            reward += 1000.0 / self.track.n_tiles
        limit = self.track_config.playfield
        if abs(x) > limit or abs(y) > limit:
            return reward - 100.0, True
        self._lap_complete = (self._tile == 0 and self.on_road
                              and self.visited.mean() > LAP_COMPLETE_PERCENT)
        return reward, self._lap_complete

    def _task_info(self) -> dict[str, Any]:
        x, y, yaw = self.physics.pose()
        forward, lateral_speed, _ = self.physics.planar_velocity()
        return {"on_road": self.on_road, "tile": self._tile,
                "tiles_visited": int(self.visited.sum()), "n_tiles": self.track.n_tiles,
                "lap_fraction": float(self.visited.mean()), "x": x, "y": y, "yaw": yaw,
                "speed": math.hypot(forward, lateral_speed), "lateral_offset": self._lateral,
                "heading_error": self._heading_error(yaw),
                "success": bool(self._lap_complete)}  # a lap, not a crash or a time-out

    def _task_before_render(self) -> None:
        """Put the follow camera over the car, car at the bottom centre, nose up the frame."""
        x, y, yaw = self.physics.pose()
        ahead = 0.3 * self.view_size  # the car sits a fifth of the way up the frame (pixel_of)
        c, s = math.cos(yaw), math.sin(yaw)
        data, camera = self.physics.data, self.physics.follow_camera
        data.cam_xpos[camera] = (x + ahead * c, y + ahead * s, 20.0)
        # camera axes as columns: image right = car's right, image up = car's forward, looking down
        data.cam_xmat[camera] = np.array([[s, c, 0.0], [-c, s, 0.0], [0.0, 0.0, 1.0]]).ravel()

    # ----- helpers ---------------------------------------------------------------------
    def pixel_of(self, points, image_size=None) -> np.ndarray:
        """(row, col) in the follow camera's image of world (x, y) ``points``, (k, 2)."""
        height, width = image_size or self.image_size
        x, y, yaw = self.physics.pose()
        ahead = 0.3 * self.view_size
        relative = np.asarray(points, np.float64).reshape(-1, 2) - (
            x + ahead * math.cos(yaw), y + ahead * math.sin(yaw))
        forward = relative @ (math.cos(yaw), math.sin(yaw))
        rightward = relative @ (math.sin(yaw), -math.cos(yaw))
        metres_per_pixel = self.view_size / height
        return np.stack([height / 2 - forward / metres_per_pixel,
                         width / 2 + rightward / metres_per_pixel], axis=1)

    @property
    def on_road(self) -> bool:
        return abs(self._lateral) <= self.track.half_width

    def _upload_road(self) -> None:
        for renderer in self.renderers():
            for mesh in self.physics.meshes.values():
                renderer.upload_mesh(mesh)

    def _safe_speed(self, tile: int, speed: float, lateral_accel: float = 7.5) -> float:
        """The speed at which the tightest corner in the next ~1.2 s of road can be taken."""
        track, tile_length = self.track, self.track_config.tile_length
        ahead = (tile + np.arange(1, int(2 + 1.2 * abs(speed) / tile_length))) % track.n_tiles
        turn = np.abs(np.angle(np.exp(1j * (track.heading[ahead]
                                            - track.heading[(ahead - 1) % track.n_tiles]))))
        radius = tile_length / max(float(turn.max()), 1e-3)
        return min(16.0, math.sqrt(lateral_accel * radius))

    def expert_action(self, noise: float = 0.0, rng: np.random.Generator | None = None):
        """Pure pursuit on the centreline with speed control; privileged (reads the true pose).

        ``noise`` adds Gaussian noise of that std to steer and gas, drawn from ``rng`` (default:
        the env's own seeded generator).
        """
        physics, track = self.physics, self.track
        x, y, yaw = physics.pose()
        speed, _, _ = physics.planar_velocity()
        tile, _, _ = track.locate((x, y))
        wheelbase = 0.64  # axle to axle in car.xml
        lookahead = max(1.5, 0.45 * abs(speed))
        steps = int(math.ceil(lookahead / self.track_config.tile_length))
        target = track.centre[(tile + steps) % track.n_tiles]
        angle = math.atan2(target[1] - y, target[0] - x) - yaw
        curvature = 2.0 * math.sin(angle) / lookahead
        steer = -math.atan(wheelbase * curvature) / self.car_config.max_steer
        target_speed = self._safe_speed(tile, speed)
        gas = float(np.clip(0.6 * (target_speed - speed), 0.0, 1.0 - 0.6 * min(abs(steer), 1.0)))
        brake = float(np.clip(0.3 * (speed - target_speed - 1.0), 0.0, 1.0))
        if noise > 0:
            rng = rng if rng is not None else self.np_random  # seeded with the env
            steer += noise * rng.standard_normal()
            gas += noise * rng.standard_normal()
        command = np.array([np.clip(steer, -1, 1), np.clip(gas, 0, 1), brake], np.float32)
        if self.discrete_actions is None:
            return command
        return int(np.argmin(np.linalg.norm(self.discrete_actions - command, axis=1)))
