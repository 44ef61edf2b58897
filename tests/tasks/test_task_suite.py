"""Checks every registered id in every observation mode (dm_control's suite_test pattern)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import load_env_creator
from gymnasium.utils.env_checker import check_env

import tasks

CASES = [(env_id, mode) for env_id in tasks.DESCRIPTIONS
         for mode in load_env_creator(gym.spec(env_id).entry_point).observation_modes]
IDS = [f"{env_id.split('/')[1]}-{mode}" for env_id, mode in CASES]


def _rollout(env_id, mode, seed, steps=40):
    """Observations flattened to arrays (dict observations too), and infos."""
    env = gym.make(env_id, obs_mode=mode)
    env.action_space.seed(seed)
    flat = lambda o: gym.spaces.utils.flatten(env.observation_space, o)  # noqa: E731
    observation, _ = env.reset(seed=seed)
    observations, infos = [flat(observation)], []
    for _ in range(steps):
        observation, _, terminated, truncated, info = env.step(env.action_space.sample())
        observations.append(flat(observation))
        infos.append(info)
        if terminated or truncated:
            break
    env.close()
    return observations, infos


@pytest.mark.parametrize(("env_id", "mode"), CASES, ids=IDS)
def test_gymnasium_env_checker(env_id, mode):
    env = gym.make(env_id, obs_mode=mode, render_mode="rgb_array").unwrapped
    check_env(env)
    env.close()


@pytest.mark.parametrize(("env_id", "mode"), CASES, ids=IDS)
def test_stable_baselines3_env_checker(env_id, mode):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, obs_mode=mode)
    sb3_check_env(env, warn=False)
    env.close()


@pytest.mark.parametrize(("env_id", "mode"), CASES, ids=IDS)
def test_observations_inside_space_and_finite(env_id, mode):
    env = gym.make(env_id, obs_mode=mode)
    observations, infos = _rollout(env_id, mode, seed=3)
    for observation in observations:
        assert env.observation_space.contains(
            gym.spaces.utils.unflatten(env.observation_space, observation))
        assert np.all(np.isfinite(observation))
    assert all("success" in info for info in infos)


@pytest.mark.parametrize(("env_id", "mode"), CASES, ids=IDS)
def test_same_seed_same_trajectory_other_seed_differs(env_id, mode):
    first, first_infos = _rollout(env_id, mode, seed=7)
    again, again_infos = _rollout(env_id, mode, seed=7)
    other, _ = _rollout(env_id, mode, seed=8)
    assert len(first) == len(again)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert first_infos == again_infos
    assert not np.array_equal(first[0], other[0])


@pytest.mark.parametrize("env_id", list(tasks.DESCRIPTIONS))
def test_pixels_are_not_blank_and_follow_the_car(env_id):
    env = gym.make(env_id, obs_mode="pixels", image_size=(48, 80))
    first, _ = env.reset(seed=0)
    assert first.shape == (48, 80, 3) and first.dtype == np.uint8
    assert first.std() > 15  # not one colour
    for _ in range(30):
        later, *_ = env.step(tasks.expert_action(env))
    assert np.abs(later.astype(int) - first.astype(int)).sum(axis=-1).astype(bool).sum() > 10
    env.close()


@pytest.mark.parametrize("env_id", list(tasks.DESCRIPTIONS))
def test_render_rgb_array_has_the_requested_size(env_id):
    env = gym.make(env_id, render_mode="rgb_array", render_size=(60, 90))
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (60, 90, 3) and frame.std() > 20
    env.close()
    env.close()  # closing twice is safe


@pytest.mark.parametrize("env_id", list(tasks.DESCRIPTIONS))
def test_module_prefixed_id_needs_no_import(env_id, tmp_path):
    import subprocess
    import sys

    code = (f"import gymnasium; env = gymnasium.make('tasks:{env_id}', obs_mode='state'); "
            "print(env.reset(seed=0)[0].shape)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            cwd=tmp_path, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str(gym.make(env_id, obs_mode="state").observation_space.shape)


@pytest.mark.parametrize("env_id", list(tasks.DESCRIPTIONS))
def test_discrete_actions_have_one_label_each(env_id):
    env = gym.make(env_id, obs_mode="state")
    labels = env.unwrapped.action_labels
    if isinstance(env.action_space, gym.spaces.Discrete):
        assert labels is not None and len(labels) == env.action_space.n
        assert len(set(labels)) == len(labels)
    else:
        assert labels is None
    env.close()
