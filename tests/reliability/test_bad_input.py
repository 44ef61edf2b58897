"""Bad input, tried systematically: each case gives a clear error that names the problem,
before any work, and leaves the environment (and any file) as it was."""

import hashlib

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import tasks
from testbed.physics import SceneError, load_mjcf

ENV_IDS = list(tasks.DESCRIPTIONS)

arrays = st.one_of(
    st.integers(-10, 10), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=3), st.none(),
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), max_size=4).map(np.array),
    st.lists(st.integers(-3, 3), max_size=4).map(np.array),
)


@pytest.fixture(scope="module")
def envs():
    made = {env_id: gym.make(env_id, obs_mode="state").unwrapped for env_id in ENV_IDS}
    yield made
    for env in made.values():
        env.close()


def _valid(space, action) -> bool:
    if isinstance(space, gym.spaces.Discrete):
        return (isinstance(action, (int, np.integer)) and not isinstance(action, bool)
                and space.contains(action))
    try:
        value = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return (value.shape == space.shape and bool(np.all(np.isfinite(value)))
            and bool(np.all(value >= space.low)) and bool(np.all(value <= space.high)))


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(env_index=st.integers(0, len(ENV_IDS) - 1), action=arrays)
def test_any_action_is_taken_or_refused_with_a_message_and_the_state_survives(
        envs, env_index, action):
    env = envs[ENV_IDS[env_index]]
    env.reset(seed=0)
    before = env.physics.data.qpos.copy()
    if _valid(env.action_space, action):
        env.step(action)
        return
    with pytest.raises(ValueError, match="action"):
        env.step(action)
    np.testing.assert_array_equal(env.physics.data.qpos, before)  # nothing was simulated
    env.step(env.action_space.sample())  # and the env still works


@pytest.mark.parametrize(("env_id", "kwargs", "message"), [
    ("testbed/MountainCar-v1", {"obs_mode": "lidar"}, "unknown obs_mode"),
    ("testbed/MountainCar-v1", {"image_size": 3}, "image_size"),
    ("testbed/MountainCar-v1", {"image_size": (64, 64, 3)}, "image_size"),
    ("testbed/MountainCar-v1", {"render_mode": "depth_array"}, "render_mode"),
    ("testbed/MountainCar-v1", {"render_quality": "ultra"}, "render_quality"),
    ("testbed/MountainCar-v1", {"position_noise": -1.0}, "position_noise"),
    ("testbed/MountainCar-v1", {"initial_position_range": (0.5, -0.5)}, "initial_position_range"),
    ("testbed/Racing-v0", {"view_size": 0.0}, "view_size"),
    ("testbed/Racing-v0", {"action_set": "wheel"}, "action_set"),
    ("testbed/Warehouse-v0", {"reward": "gold"}, "reward"),
    ("testbed/Warehouse-v0", {"action_set": "mecanum"}, "action_set"),
])
def test_bad_environment_arguments_name_the_argument(env_id, kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make(env_id, **kwargs)


@pytest.mark.parametrize("text", [
    "<mujoco><worldbody><body></mujoco>",  # not well formed
    "<mujoco><worldbody><geom type='box' size='1 1'/><bogus/></worldbody></mujoco>",
    "",
    "\x00\x01binary",
])
def test_malformed_mjcf_gives_a_scene_error_naming_the_file(tmp_path, text):
    path = tmp_path / "scene.xml"
    path.write_text(text)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    with pytest.raises(SceneError, match="scene.xml"):
        load_mjcf(path)
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest
