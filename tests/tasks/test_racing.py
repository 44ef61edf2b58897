"""The racing task: tracks, the car's physics, the camera, the reward and the demonstrator."""

import gymnasium as gym
import numpy as np
import pytest

import tasks
from tasks.racing import CARRACING_ACTIONS, PAPER_ACTIONS, RacingEnv
from tasks.tracks import TrackConfig, generate_track


def _segments_cross(a0, a1, b0, b1):
    """Proper intersection of every segment a with every segment b, (len(a), len(b))."""
    def orient(p, q, r):
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                       - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))
    a0, a1 = a0[:, None], a1[:, None]
    b0, b1 = b0[None], b1[None]
    return ((orient(a0, a1, b0) * orient(a0, a1, b1) < 0)
            & (orient(b0, b1, a0) * orient(b0, b1, a1) < 0))


@pytest.mark.parametrize("seed", range(100))
def test_tracks_are_closed_simple_and_inside_the_playfield(seed):
    config = TrackConfig()
    track = generate_track(np.random.default_rng(seed), config)
    assert 150 <= track.n_tiles <= 400
    steps = np.linalg.norm(track.tile_end - track.centre, axis=1)
    assert np.allclose(steps, config.tile_length, rtol=0.1)  # closed: the last tile meets the first
    left, right = track.edges()
    kerb_edge = np.abs(np.concatenate([left, right])).max() + config.kerb_width
    assert kerb_edge < config.playfield
    edges = np.concatenate([left, right])
    ends = np.concatenate([np.roll(left, -1, 0), np.roll(right, -1, 0)])
    crossing = _segments_cross(edges, ends, edges, ends)
    assert not crossing.any(), "a road edge crosses another"


def test_same_seed_same_track_and_every_reset_draws_a_new_one():
    first = RacingEnv("state")
    again = RacingEnv("state")
    first.reset(seed=5)
    again.reset(seed=5)
    np.testing.assert_array_equal(first.track.centre, again.track.centre)
    before = first.track.centre
    first.reset()
    assert first.track.centre.shape != before.shape or not np.allclose(first.track.centre, before)


def test_action_sets():
    assert RacingEnv("state").action_space.shape == (3,)
    assert RacingEnv("state", action_set="paper").action_space.n == len(PAPER_ACTIONS) == 3
    assert RacingEnv("state", action_set="carracing").action_space.n == len(CARRACING_ACTIONS)
    with pytest.raises(ValueError, match="action_set must be one of"):
        RacingEnv("state", action_set="joystick")


def _speed_after_gas(env, steps=100):
    env.reset(seed=0)
    for _ in range(steps):
        _, _, _, _, info = env.step(np.array([0.0, 1.0, 0.0], np.float32))
    return info["speed"]


def test_rear_wheel_drive_needs_rear_wheel_friction():
    env = RacingEnv("state")
    assert _speed_after_gas(env) > 4.0
    physics = env.physics
    rear = physics.wheel_geoms[2:]
    physics.model.geom_friction[rear] = 0.0
    assert _speed_after_gas(env) < 0.2


def test_brake_stops_the_car_and_steering_turns_it():
    env = RacingEnv("state")
    _speed_after_gas(env, 80)
    for _ in range(60):
        _, _, _, _, info = env.step(np.array([0.0, 0.0, 1.0], np.float32))
    assert info["speed"] < 0.5
    for steer, sign in ((-1.0, 1.0), (1.0, -1.0)):  # CarRacing: steer -1 turns left
        env.reset(seed=0)
        for _ in range(80):
            observation, *_ = env.step(np.array([steer, 0.3, 0.0], np.float32))
        assert np.sign(observation[RacingEnv.STATE_FIELDS.index("yaw_rate")]) == sign


def test_camera_follows_the_car_and_road_and_grass_are_where_the_track_says():
    env = RacingEnv("pixels", image_size=96)
    for seed in range(3):
        frame, _ = env.reset(seed=seed)
        x, y, yaw = env.physics.pose()
        row, col = env.pixel_of([(x, y)])[0].round().astype(int)
        assert abs(col - 48) <= 1 and 70 <= row <= 85  # bottom centre
        bonnet = (x + 0.3 * np.cos(yaw), y + 0.3 * np.sin(yaw))  # ahead of the cabin
        row, col = env.pixel_of([bonnet])[0].round().astype(int)
        red, green, blue = frame[row, col].astype(int)
        assert red > 150 and green < 80 and blue < 80  # the car's red body
        track = env.track
        normal = np.stack([-np.sin(track.heading), np.cos(track.heading)], 1)
        ahead = np.arange(3, 12) * 1  # tiles in front of the car
        checked = {True: 0, False: 0}
        for points, expect_road in ((track.centre[ahead], True),
                                    (track.centre[ahead] + 3.5 * normal[ahead], False),
                                    (track.centre[ahead] - 3.5 * normal[ahead], False)):
            for point, (r, c) in zip(points, env.pixel_of(points).round().astype(int), strict=True):
                if not (0 <= r < 96 and 0 <= c < 96) or track.on_road(point) != expect_road:
                    continue  # off the frame, or a bend brings the road beside the point
                red, green, blue = frame[r, c].astype(int)
                if expect_road:
                    assert abs(red - green) < 12 and abs(green - blue) < 12  # grey
                else:
                    assert green > red + 40 and green > blue + 40  # grass
                checked[expect_road] += 1
        assert checked[True] >= 5 and checked[False] >= 5, checked


def test_each_tile_pays_once_and_the_lap_completes():
    env = gym.make("testbed/Racing-v0", obs_mode="state")
    env.reset(seed=1)
    total, visits = 0.0, []
    for _ in range(1000):
        _, reward, terminated, truncated, info = env.step(tasks.expert_action(env))
        total += reward
        visits.append(info["tiles_visited"])
        if terminated or truncated:
            break
    n = info["n_tiles"]
    assert terminated and info["lap_fraction"] > 0.95 and info["tile"] == 0
    assert np.all(np.diff(visits) >= 0) and np.all(np.diff(visits) <= 1)
    assert total == pytest.approx(1000.0 * info["tiles_visited"] / n - 0.1 * len(visits))
    # driving back over visited tiles pays nothing
    unwrapped = env.unwrapped
    unwrapped.reset(seed=2)
    unwrapped.visited[:] = True
    _, reward, *_ = unwrapped.step(np.array([0.0, 0.5, 0.0], np.float32))
    assert reward == pytest.approx(-0.1)


def test_info_gives_the_offset_and_heading_relative_to_the_road():
    env = RacingEnv("state")
    env.reset(seed=3)
    start, heading = env.track.centre[0], float(env.track.heading[0])
    normal = np.array([-np.sin(heading), np.cos(heading)])
    x, y = start + 0.8 * normal  # 0.8 m left of the centreline, turned 0.5 rad to the left
    env.physics.place(float(x), float(y), heading + 0.5)
    observation, *_, info = env.step(np.array([0.0, 0.0, 0.0], np.float32))
    assert info["heading_error"] == pytest.approx(0.5, abs=0.05)
    assert abs(info["lateral_offset"]) == pytest.approx(0.8, abs=0.1)
    assert observation[-1] == pytest.approx(info["heading_error"])  # the state's last field


def test_leaving_the_playfield_costs_100_and_ends_the_episode():
    env = RacingEnv("state")
    env.reset(seed=0)
    limit = env.track_config.playfield
    env.physics.place(limit + 1.0, 0.0, 0.0)
    _, reward, terminated, _, _ = env.step(np.array([0.0, 0.0, 0.0], np.float32))
    assert terminated and reward == pytest.approx(-100.1)


@pytest.mark.parametrize("seed", range(10))
def test_demonstrator_visits_95_percent_of_the_tiles(seed):
    env = gym.make("testbed/Racing-v0", obs_mode="state")
    env.reset(seed=100 + seed)
    for _ in range(1000):
        _, _, terminated, truncated, info = env.step(tasks.expert_action(env))
        if terminated or truncated:
            break
    assert info["tiles_visited"] >= 0.95 * info["n_tiles"]


def test_demonstrator_noise_is_seeded_and_discrete_modes_get_discrete_actions():
    env = RacingEnv("state")
    env.reset(seed=0)
    a = env.expert_action(noise=0.2, rng=np.random.default_rng(1))
    b = env.expert_action(noise=0.2, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, env.expert_action())
    paper = RacingEnv("state", action_set="paper")
    paper.reset(seed=0)
    assert paper.action_space.contains(paper.expert_action())


def test_a_crash_or_a_time_out_is_no_success_only_a_lap_is():
    env = RacingEnv("state")
    env.reset(seed=0)
    env.visited[:int(0.98 * len(env.visited))] = True  # most of a lap driven
    env.physics.place(env.track_config.playfield + 1.0, 0.0, 0.0)
    _, reward, terminated, _, info = env.step(np.array([0.0, 0.0, 0.0], np.float32))
    assert terminated and reward == pytest.approx(-100.1) and not info["success"]
    assert info["lap_fraction"] > 0.95


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="view_size"):
        RacingEnv("state", view_size=0.5)
    with pytest.raises(ValueError, match="car must be a CarConfig or a dict"):
        RacingEnv("state", car="fast")
    with pytest.raises(ValueError, match="track: TrackConfig has no radius_of_nothing; its fields"):
        RacingEnv("state", track={"radius_of_nothing": 1.0})
    env = RacingEnv("state", car={"frame_skip": 2})  # as --env-kwarg car='{...}' gives it
    assert env.car_config.frame_skip == 2
    with pytest.raises(ValueError, match="reset option track must be a Track"):
        env.reset(seed=0, options={"track": "oval"})
    env.reset(seed=0)
    big = generate_track(np.random.default_rng(0), TrackConfig(tile_length=0.2))
    assert big.n_tiles > env.car_config.max_tiles
    centre, pose = env.track.centre.copy(), env.physics.data.qpos.copy()
    with pytest.raises(ValueError, match="has .* tiles; at most"):
        env.reset(seed=1, options={"track": big})
    # refused before anything was reset: the same track and car, and the episode goes on
    np.testing.assert_array_equal(env.track.centre, centre)
    np.testing.assert_array_equal(env.physics.data.qpos, pose)
    env.step(np.array([0.0, 0.5, 0.0], np.float32))
    small = RacingEnv("state", track={"tile_length": 0.2})  # more tiles than fit
    with pytest.raises(ValueError, match="the generated track has"):
        small.reset(seed=0)
    with pytest.raises(RuntimeError, match="call reset\\(\\) before step\\(\\)"):
        small.step(np.array([0.0, 0.5, 0.0], np.float32))  # a half-built episode
    for settings, message in (({"track": {"tile_length": 0.0}}, "tile_length must be a finite"),
                              ({"track": {"checkpoints": 2}}, "checkpoints must be an integer"),
                              ({"track": {"radius": 80.0}}, "does not fit the 45.0 m playfield"),
                              ({"car": {"max_steer": 0.9}}, "the steering joints' range"),
                              ({"car": {"max_tiles": 0}}, "max_tiles must be an integer >= 8")):
        with pytest.raises(ValueError, match=message):  # at construction, not at reset
            RacingEnv("state", **settings)
    with pytest.raises(ValueError, match="unknown obs_mode"):
        RacingEnv("lidar")
