"""The mountain car is real physics, calibrated to be underactuated, and solvable by pumping."""

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tasks
from tasks.mountain_car import GOAL_POSITION, MAX_SPEED, VALLEY_POSITION
from testbed.policies import make_policy


def _episode(env, act, steps, **reset_options):
    env.reset(seed=0, options=reset_options or None)
    for step in range(1, steps + 1):
        _, _, terminated, truncated, info = env.step(act())
        if terminated:
            return step, info
        if truncated:
            break
    return None, info


def test_car_is_moved_only_by_motor_gravity_and_contacts():
    env = gym.make("testbed/MountainCar-v1", obs_mode="state")
    physics = env.unwrapped.physics
    env.reset(seed=0)
    touching = []
    for _ in range(150):
        *_, terminated, _, _ = env.step(tasks.expert_action(env))
        assert not physics.has_external_forces()
        touching.append(physics.wheels_on_hill())
        if terminated:
            break
    # Fast over the convex crest the car may leave the road briefly, as a real one would.
    assert np.mean(np.array(touching) >= 1) > 0.8
    # At rest in the valley with the motor idle, both wheels sit on the hill and the car stays.
    continuous = gym.make("testbed/MountainCarContinuous-v1", obs_mode="state")
    continuous.reset(seed=0, options={"position": VALLEY_POSITION})
    for _ in range(100):
        _, _, _, _, info = continuous.step(np.zeros(1, dtype=np.float32))
    assert continuous.unwrapped.physics.wheels_on_hill() == 2
    assert abs(info["position"] - VALLEY_POSITION) < 5e-3


def test_motor_drives_the_car_both_ways():
    env = gym.make("testbed/MountainCar-v1", obs_mode="state")
    for action, sign in ((1, 1.0), (0, -1.0)):
        env.reset(seed=0, options={"position": VALLEY_POSITION})
        for _ in range(15):
            _, _, _, _, info = env.step(action)
        assert sign * (info["position"] - VALLEY_POSITION) > 0.03


def test_full_throttle_right_from_rest_in_the_valley_never_reaches_the_goal():
    env = gym.make("testbed/MountainCar-v1", obs_mode="state", max_episode_steps=500)
    reached, info = _episode(env, lambda: 1, 500, position=VALLEY_POSITION)
    assert reached is None
    assert info["position"] < GOAL_POSITION - 0.3


@pytest.mark.parametrize("start", np.linspace(-0.6, -0.4, 11).round(3).tolist())
def test_energy_pumping_demonstrator_reaches_the_goal_within_200_steps(start):
    env = gym.make("testbed/MountainCar-v1", obs_mode="state")
    reached, info = _episode(env, lambda: tasks.expert_action(env), 200, position=start)
    assert reached is not None and info["success"]


def test_switching_random_agent_succeeds_about_as_often_as_on_gymnasiums_continuous_car():
    """Gymnasium's MountainCarContinuous with actions +-1 lets this agent reach the top in
    52% of 200-step episodes (docs/tasks.md); the calibrated car should be comparable."""
    env = gym.make("testbed/MountainCar-v1", obs_mode="state")
    successes = 0
    for episode in range(100):
        act = make_policy("switching", env, seed=episode)
        observation, _ = env.reset(seed=episode)
        for _ in range(200):
            observation, _, terminated, truncated, _ = env.step(act(observation))
            if terminated or truncated:
                break
        successes += terminated
    assert 30 <= successes <= 70


@pytest.mark.parametrize("start", [-0.6, -0.5, -0.4])
def test_one_swing_reaches_the_flag_within_the_papers_planning_horizon(start):
    """Thirty steps left then right (a branch of the K=30, D=3 tree) reaches the flag within
    90 steps, where throttling right all the way does not."""
    env = gym.make("testbed/MountainCar-v1", obs_mode="state")
    for plan, reaches in (((0,) * 30 + (1,) * 60, True), ((1,) * 90, False)):
        env.reset(seed=0, options={"position": start})
        for action in plan:
            _, _, terminated, _, _ = env.step(action)
            if terminated:
                break
        assert terminated == reaches, (start, plan[0])


def test_random_start_velocity_lets_some_starts_at_minus_half_reach_the_goal_throttling_right():
    env = gym.make("testbed/MountainCarRandomVelocity-v1", obs_mode="state")
    outcomes, speeds = [], []
    for seed in range(40):
        observation, info = env.reset(seed=seed, options={"position": -0.5})
        speeds.append(abs(info["velocity"]))
        for _ in range(200):
            observation, _, terminated, truncated, info = env.step(1)
            speeds.append(abs(info["velocity"]))
            if terminated or truncated:
                break
        outcomes.append(terminated)
    assert 0 < sum(outcomes) < len(outcomes)
    assert max(speeds) < MAX_SPEED


def test_crashing_into_the_wall_at_full_start_speed_keeps_the_state_inside_its_space():
    env = gym.make("testbed/MountainCarRandomVelocity-v1", obs_mode="state")
    for seed in range(30):
        observation, _ = env.reset(seed=seed)
        for step in range(200):
            observation, _, terminated, truncated, _ = env.step(0 if seed % 2 else step // 40 % 2)
            assert env.observation_space.contains(observation), observation
            if terminated or truncated:
                break


def _collides(model, first: int, second: int) -> bool:
    """MuJoCo's contact filter for two geoms of different bodies."""
    return bool(model.geom_contype[first] & model.geom_conaffinity[second]
                or model.geom_contype[second] & model.geom_conaffinity[first])


def test_the_chassis_meets_the_buffer_stop_but_leaves_the_road_to_the_wheels_exactly():
    """Leaving the chassis out of the road's contacts saves a quarter of each physics step;
    giving them back must not change an episode that pumps, jumps the crest or hits the stop."""
    lean = gym.make("testbed/MountainCarRandomVelocity-v1", obs_mode="state")
    full = gym.make("testbed/MountainCarRandomVelocity-v1", obs_mode="state")
    model = full.unwrapped.physics.model
    geom = full.unwrapped.physics.id
    chassis, hill, wall = (geom("geom", name) for name in ("car/chassis", "hill", "left_wall"))
    assert not _collides(model, chassis, hill) and _collides(model, chassis, wall)
    for wheel in full.unwrapped.physics.wheel_geoms:
        assert _collides(model, wheel, hill) and _collides(model, wheel, wall)
    model.geom_contype[chassis] = model.geom_conaffinity[chassis] = 3
    assert _collides(model, chassis, hill)
    airborne = 0
    for seed in range(12):
        for env in (lean, full):
            env.reset(seed=seed)
        for step in range(200):
            action = tasks.expert_action(lean) if seed % 3 else (0 if seed % 2 else step // 40 % 2)
            outcomes = [env.step(action)[2:4] for env in (lean, full)]
            lean_state, full_state = (env.unwrapped.physics.data for env in (lean, full))
            assert np.array_equal(lean_state.qpos, full_state.qpos), (seed, step)
            assert np.array_equal(lean_state.qvel, full_state.qvel), (seed, step)
            airborne += lean.unwrapped.physics.wheels_on_hill() == 0
            if any(outcomes[0]):
                assert outcomes[0] == outcomes[1]
                break
    assert airborne > 0  # the episodes include jumps, where a chassis could land first


def test_noisy_position_has_the_configured_noise():
    env = gym.make("testbed/MountainCar-v1", position_noise=0.05)
    observation, info = env.reset(seed=0, options={"position": VALLEY_POSITION})
    errors = [observation[0] - info["position"]]
    for _ in range(199):
        observation, _, _, _, info = env.step(0)
        errors.append(observation[0] - info["position"])
    assert 0.04 < np.std(errors) < 0.06


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"obs_mode": "velocity"}, "unknown obs_mode 'velocity'"),
    ({"position_noise": -1.0}, "position_noise must be"),
    ({"initial_position_range": (0.0, -1.0)}, "initial_position_range must satisfy"),
    ({"image_size": 0}, "image_size must be"),
    ({"render_mode": "depth"}, "render_mode must be None or 'rgb_array'"),
    ({"render_quality": "ultra"}, "render_quality must be one of"),
    ({"continuous": "False"}, "continuous must be True or False"),  # was truthy: continuous
    ({"image_size": 64.0}, "image_size must be"),
    ({"config": {"motor_gear": float("nan")}}, "motor_gear must be a finite number > 0"),
    ({"config": {"wall_clearance": -1.0}}, "wall_clearance must be a finite number >= 0"),
    ({"config": {"frame_skip": 0}}, "frame_skip must be an integer >= 1"),
])
def test_bad_environment_arguments_are_rejected_clearly(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make("testbed/MountainCar-v1", **kwargs)


@pytest.mark.parametrize("action", [2, -1, 1.0, "left", np.array([1, 0]), True])
def test_bad_discrete_actions_are_rejected(action):
    env = gym.make("testbed/MountainCar-v1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="invalid action"):
        env.step(action)


@pytest.mark.parametrize(("action", "message"), [
    (np.array([np.nan], dtype=np.float32), "NaN or infinite"),
    (np.array([np.inf], dtype=np.float32), "NaN or infinite"),
    (np.array([1.5], dtype=np.float32), "outside Box"),
    (np.array([0.5, 0.5], dtype=np.float32), "invalid action shape"),
    ("fast", "expected numbers"),
])
def test_bad_continuous_actions_are_rejected(action, message):
    env = gym.make("testbed/MountainCarContinuous-v1")
    env.reset(seed=0)
    before = env.unwrapped.physics.data.qpos.copy()
    with pytest.raises(ValueError, match=message):
        env.step(action)
    np.testing.assert_array_equal(env.unwrapped.physics.data.qpos, before)


_CONTINUOUS = gym.make("testbed/MountainCarContinuous-v1", obs_mode="state")  # shared by examples


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=1,
                max_size=3))
def test_any_continuous_action_is_either_applied_or_rejected_before_stepping(values):
    env = _CONTINUOUS
    env.reset(seed=0)
    action = np.array(values, dtype=np.float32)
    valid = action.shape == (1,) and bool(np.all(np.isfinite(action))) and abs(action[0]) <= 1
    before = env.unwrapped.physics.data.time
    if valid:
        env.step(action)
        assert env.unwrapped.physics.data.time > before
    else:
        with pytest.raises(ValueError):
            env.step(action)
        assert env.unwrapped.physics.data.time == before


@pytest.mark.parametrize(("options", "message"), [
    ({"position": float("nan")}, "position must be a number in"),  # crashed the process
    ({"position": 2.0}, "position must be a number in"),  # beyond the end of the hill
    ({"position": 0.45}, "position must be a number in \\[-1.2, 0.45\\)"),  # at the flag
    ({"velocity": 20}, "velocity must be a number in"),
    ({"velocity": "fast"}, "velocity must be a number in"),
    ({"positon": 0.3}, "unknown reset option.*'positon'.*accepts position, velocity"),
])
def test_bad_reset_options_are_refused_before_the_episode_changes(options, message):
    env = gym.make("testbed/MountainCar-v1", obs_mode="state")
    first, _ = env.reset(seed=0, options={"position": -0.5})
    env.step(1)
    before = env.unwrapped.physics.data.qpos.copy()
    with pytest.raises(ValueError, match=message):
        env.reset(seed=1, options=options)
    np.testing.assert_array_equal(env.unwrapped.physics.data.qpos, before)  # nothing reset
    env.step(1)  # the episode goes on
    again, _ = env.reset(seed=0, options={"position": np.float32(-0.5), "velocity": 0})
    np.testing.assert_array_equal(again, first)


def test_a_start_at_the_flag_and_a_step_before_any_reset_are_refused():
    from tasks.mountain_car import MountainCarEnv

    with pytest.raises(ValueError, match="must end short of the flag"):
        MountainCarEnv("state", initial_position_range=(0.45, 0.45))
    env = MountainCarEnv("state")  # unwrapped: no OrderEnforcing
    with pytest.raises(RuntimeError, match="call reset\\(\\) before step\\(\\)"):
        env.step(1)


def test_config_from_a_dict_as_env_kwarg_gives_it():
    from tasks.mountain_car import MountainCarEnv

    env = MountainCarEnv("state", config={"motor_gear": 0.2})
    assert env.config.motor_gear == 0.2 and env.config.frame_skip == 20
    assert env.physics.model.actuator_gear[env.physics.throttle, 0] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="MountainCarConfig has no gear; its fields are motor"):
        MountainCarEnv("state", config={"gear": 0.2})
