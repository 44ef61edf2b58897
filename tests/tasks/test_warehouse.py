"""The warehouse: layouts, the robot's drive, the demonstrator, the push."""

import gymnasium as gym
import numpy as np
import pytest
from scipy import ndimage

import tasks
from tasks.warehouse import MAX_ANGULAR, RACK_DEPTH, WarehouseEnv, draw_layout, layout_problems


def _free_space(layout, resolution=0.05, robot_radius=0.36):
    """Occupancy of the hall inflated by the robot's radius: True where its centre may go."""
    x0, x1, y0, y1 = layout.walls
    xs = np.arange(x0, x1, resolution)
    ys = np.arange(y0, y1, resolution)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    blocked = np.zeros(gx.shape, bool)
    for y in layout.row_y:
        blocked |= (np.abs(gx) <= layout.half_length) & (np.abs(gy - y) <= RACK_DEPTH / 2)
    for x, y, hx, hy, _ in layout.clutter:
        blocked |= (np.abs(gx - x) <= hx) & (np.abs(gy - y) <= hy)
    blocked = ndimage.binary_dilation(blocked, iterations=int(robot_radius / resolution))
    border = int(robot_radius / resolution)
    blocked[:border], blocked[-border:], blocked[:, :border], blocked[:, -border:] = (True,) * 4
    return ~blocked, xs, ys


@pytest.mark.parametrize("seed", range(30))
def test_every_aisle_is_reachable_and_the_robot_starts_free(seed):
    env = WarehouseEnv("state")
    env.reset(seed=seed)
    layout = env.layout
    assert not layout_problems(layout)
    assert 3 <= layout.aisles <= 5
    free, xs, ys = _free_space(layout)
    regions, _ = ndimage.label(free)
    x, y, _ = env.physics.pose()
    start = regions[np.argmin(np.abs(xs - x)), np.argmin(np.abs(ys - y))]
    assert start > 0, "the robot starts inside an obstacle"
    for centre in layout.aisle_y:
        for end in (-layout.half_length + 0.5, 0.0, layout.half_length - 0.5):
            assert regions[np.argmin(np.abs(xs - end)), np.argmin(np.abs(ys - centre))] == start
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert info["collisions"] == 0


def test_same_seed_same_layout_other_seed_differs():
    a, b = (draw_layout(np.random.default_rng(4)) for _ in range(2))
    np.testing.assert_array_equal(a.row_y, b.row_y)
    np.testing.assert_array_equal(a.clutter, b.clutter)
    c = draw_layout(np.random.default_rng(5))
    assert a.row_y.shape != c.row_y.shape or not np.allclose(a.row_y, c.row_y)


@pytest.mark.parametrize("command", [(0.5, 0.0), (0.3, 0.8), (0.0, -1.0), (-0.4, 0.0)])
def test_commanded_velocities_are_reached_within_10_percent_after_half_a_second(command):
    env = WarehouseEnv("state")
    env.reset(seed=0)
    for _ in range(5):  # 10 Hz control: 0.5 s
        _, _, _, _, info = env.step(np.array(command, np.float32))
    linear, angular = command
    assert info["forward_speed"] == pytest.approx(linear, abs=0.1 * max(abs(linear), 0.1))
    assert info["yaw_rate"] == pytest.approx(angular, abs=0.1 * max(abs(angular), 0.1))


@pytest.mark.parametrize("seed", range(5))
def test_demonstrator_keeps_to_the_aisle_centre_and_never_collides(seed):
    env = gym.make("testbed/Warehouse-v0", obs_mode="state")
    env.reset(seed=seed)
    offsets = []
    for _ in range(1000):
        _, _, _, _, info = env.step(tasks.expert_action(env))
        assert info["collisions"] == 0
        if info["aisle"] >= 0:
            offsets.append(info["aisle_offset"])
        physics = env.unwrapped.physics
        assert not physics.has_external_forces()  # only the wheels move the robot
    assert len(offsets) > 700  # the rest in the cross aisles, turning round
    assert np.sqrt(np.mean(np.square(offsets))) < 0.15


@pytest.mark.parametrize("seed", range(3))
def test_driving_across_the_aisles_meets_a_rack_and_is_stopped_by_it(seed):
    """Racks, clutter and walls are moved per layout after compiling: they must still collide."""
    env = WarehouseEnv("state", reward="centred")
    env.reset(seed=seed)
    for _ in range(40):  # turn to face +y, across the racks
        yaw = env.physics.pose()[2]
        error = np.remainder(np.pi / 2 - yaw + np.pi, 2 * np.pi) - np.pi
        env.step(np.array([0.0, np.clip(3 * error, -MAX_ANGULAR, MAX_ANGULAR)], np.float32))
    start_y, hit = env.physics.pose()[1], False
    for _ in range(150):
        _, reward, _, _, info = env.step(np.array([0.8, 0.0], np.float32))
        if info["collisions"]:
            hit = True
            assert reward < 0  # the centred reward's penalty
    above = [y for y in env.layout.row_y if y > start_y]
    assert hit
    # stopped at the first rack row ahead, not driven through it or out of the hall
    assert info["y"] < min(above) - RACK_DEPTH / 2


@pytest.mark.parametrize("seed", range(8))
def test_the_demonstrator_with_random_actions_turns_round_clear_of_the_racks(seed):
    """``generate --policy expert --noise 0.2`` on the discrete actions, which all drive
    forward: a turn started beside a rack end swept into it and pinned the robot there."""
    env = gym.make("testbed/WarehouseDiscrete-v0", obs_mode="state")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    turns = 0
    for _ in range(1000):
        direction = env.unwrapped._expert_direction
        action = int(rng.integers(3)) if rng.random() < 0.2 else tasks.expert_action(env)
        _, _, _, _, info = env.step(action)
        assert info["collisions"] == 0
        turns += env.unwrapped._expert_direction != direction
    assert turns >= 3  # up and down the aisles, not stuck


def test_push_moves_the_robot_and_the_demonstrator_recovers():
    env = WarehouseEnv("state")
    env.reset(seed=1)
    for _ in range(20):
        env.step(env.expert_action())
    env.push(displacement=(0.0, 0.4, 0.3))
    _, _, _, _, info = env.step(env.expert_action())
    assert abs(info["aisle_offset"]) > 0.3
    for _ in range(40):
        _, _, _, _, info = env.step(env.expert_action())
    assert abs(info["aisle_offset"]) < 0.1
    physics = env.physics
    before = physics.data.qvel[physics.root_dof:physics.root_dof + 2].copy()
    env.push(velocity=(0.0, 1.0))
    np.testing.assert_allclose(physics.data.qvel[physics.root_dof:physics.root_dof + 2] - before,
                               [0.0, 1.0])
    with pytest.raises(ValueError, match="push takes a finite velocity"):
        env.push(velocity=(np.nan, 0.0))


def test_pixels_show_the_aisle_and_change_as_the_robot_drives():
    env = WarehouseEnv("pixels", image_size=(48, 64))
    first, _ = env.reset(seed=2)
    assert first.shape == (48, 64, 3) and first.std() > 20
    for _ in range(10):
        later, *_ = env.step(env.expert_action())
    assert np.abs(later.astype(int) - first.astype(int)).mean() > 3


def test_discrete_mode_and_bad_settings():
    env = WarehouseEnv("state", action_set="paper")
    assert env.action_space.n == 3
    env.reset(seed=0)
    assert env.action_space.contains(env.expert_action())
    with pytest.raises(ValueError, match="reward must be one of"):
        WarehouseEnv("state", reward="money")
    continuous = WarehouseEnv("state")
    continuous.reset(seed=0)
    with pytest.raises(ValueError, match="is outside Box"):
        continuous.step(np.array([0.1, MAX_ANGULAR * 2], np.float32))


def test_views_are_distinct_enough_to_tell_where_the_robot_is():
    """Nearest-frame retrieval: frames of a noisy drive, matched against a clean drive of the
    same aisles, mostly come from within 1 m (issue 4 asks for this figure)."""
    env = WarehouseEnv("pixels")
    env.reset(seed=0)
    database, database_xy, queries, query_xy = [], [], [], []
    for aisle in range(env.layout.aisles):
        for noisy in (False, True):
            env.reset(seed=0, options={"aisle": aisle})
            rng = np.random.default_rng(aisle)
            for step in range(120):
                observation, _, _, _, info = env.step(
                    env.expert_action(noise=0.15 if noisy else 0.0, rng=rng))
                if not noisy:
                    database.append(observation.ravel().astype(np.float32))
                    database_xy.append((info["x"], info["y"]))
                elif step % 10 == 5:
                    queries.append(observation.ravel().astype(np.float32))
                    query_xy.append((info["x"], info["y"]))
    database, queries = np.stack(database), np.stack(queries)
    distance = (queries**2).sum(1)[:, None] - 2 * queries @ database.T + (database**2).sum(1)
    nearest = np.asarray(database_xy)[distance.argmin(1)]
    within = np.linalg.norm(nearest - np.asarray(query_xy), axis=1) < 1.0
    print(f"nearest-frame retrieval within 1 m: {within.mean():.2f} of {len(within)}")
    assert within.mean() >= 0.6


def test_rgbd_gives_depth_in_metres_matching_the_aisle_ahead():
    env = WarehouseEnv("rgbd", image_size=32)
    observation, _ = env.reset(seed=0)
    assert env.observation_space.contains(observation)
    depth = observation["depth"]
    x, _, yaw = env.physics.pose()
    wall = env.layout.walls[1] if np.cos(yaw) > 0 else env.layout.walls[0]
    ahead = abs(wall - x) - 0.24  # the camera sits 0.24 m ahead of the base centre
    centre = float(np.median(depth[14:18, 14:18]))  # straight down the aisle: the end wall
    assert centre == pytest.approx(ahead, rel=0.1)
    assert depth[-1].mean() < centre  # the floor in front is nearer


def test_layout_ranges_beyond_the_scene_are_refused_and_an_asked_for_aisle_is_drawn():
    from tasks.warehouse import MAX_ROWS, LayoutRanges

    with pytest.raises(ValueError, match=rf"aisles must be .* <= {MAX_ROWS - 1}"):
        LayoutRanges(aisles=(MAX_ROWS, MAX_ROWS))  # one more rack row than the scene holds
    with pytest.raises(ValueError, match="clutter must be"):
        LayoutRanges(clutter=(3, 2))
    for bad, reason in (({"aisles": 3}, "aisles must be a \\(low, high\\) pair"),
                        ({"aisle_width": 2.0}, "aisle_width must be a \\(low, high\\) pair"),
                        ({"aisle_width": (0.5, 0.6)}, "1.12 <= low <= high"),
                        ({"aisles": [3, 4, 5]}, "aisles must be a \\(low, high\\) pair"),
                        ({"modules": [4.5, 5]}, "modules must be whole numbers"),
                        ({"aisle": [3, 4]}, "LayoutRanges has no aisle; its fields are aisles")):
        with pytest.raises(ValueError, match=reason):
            WarehouseEnv("state", layout=bad)
    env = WarehouseEnv("state", layout={"aisles": [3, 3], "modules": [4, 4]})  # JSON's form
    env.reset(seed=0)
    assert env.layout.aisles == 3 and env.ranges.aisles == (3, 3)
    with pytest.raises(ValueError, match=r"aisle must be an aisle index, 0 to 2"):
        env.reset(seed=0, options={"aisle": 3})
    with pytest.raises(ValueError, match="aisle index"):
        env.reset(seed=0, options={"aisle": -1})  # was the last aisle, silently
    varied = WarehouseEnv("state")  # 3 to 5 aisles: aisle 4 exists in some layouts only
    counts = {}
    for seed in range(12):
        varied.reset(seed=seed)
        counts[seed] = varied.layout.aisles
    fewer = next(seed for seed, count in counts.items() if count < 5)
    varied.reset(seed=fewer, options={"aisle": 4})  # that seed's first layout lacks aisle 4
    assert varied.layout.aisles == 5
    assert varied.layout.aisle_of(*varied.physics.pose()[:2])[0] == 4
