"""The base class's renderer lifecycle, memory use and vector environments."""

import gc

import gymnasium as gym
import numpy as np
import psutil

from testbed.bench import memory_growth


def test_renderer_is_created_lazily_reused_and_closed_twice_safely():
    env = gym.make("testbed/MountainCar-v1", obs_mode="pixels").unwrapped
    assert env._observation_renderer is None
    env.reset(seed=0)
    renderer = env._observation_renderer
    env.step(1)
    assert env._observation_renderer is renderer
    env.close()
    env.close()
    assert env._observation_renderer is None
    observation, _ = env.reset(seed=0)  # a closed env renders again on demand
    assert observation.std() > 0
    env.close()


def test_closing_from_another_thread_is_refused_before_any_gl_call():
    import threading

    env = gym.make("testbed/MountainCar-v1", obs_mode="pixels", render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    env.render()
    refused = []

    def close_elsewhere():
        try:
            env.close()
        except RuntimeError as error:
            refused.append(str(error))

    thread = threading.Thread(target=close_elsewhere)
    thread.start()
    thread.join()
    assert len(refused) == 1 and "close it (or its env) in the thread that made it" in refused[0]
    assert len(env.renderers()) == 2  # both still open, and closed here as usual
    env.close()
    assert env.renderers() == []


def test_many_resets_with_renders_do_not_grow_memory():
    growth = memory_growth("testbed/MountainCar-v1", 2000, obs_mode="state")
    assert growth < 20, f"memory grew by {growth:.1f} MB over 2000 resets"


def test_making_and_closing_environments_does_not_leak_gl_contexts():
    process = psutil.Process()
    for _ in range(3):
        env = gym.make("testbed/MountainCar-v1", obs_mode="pixels")
        env.reset(seed=0)
        env.close()
    gc.collect()
    before = process.memory_info().rss
    for _ in range(30):
        env = gym.make("testbed/MountainCar-v1", obs_mode="pixels")
        env.reset(seed=0)
        env.close()
    gc.collect()
    assert (process.memory_info().rss - before) / 1e6 < 40


def test_async_vector_env_with_spawn_renders_in_each_worker():
    envs = gym.make_vec("testbed/MountainCar-v1", num_envs=2, vectorization_mode="async",
                        vector_kwargs={"context": "spawn"}, obs_mode="pixels", image_size=32)
    try:
        observations, infos = envs.reset(seed=[1, 2])
        assert observations.shape == (2, 32, 32, 3)
        observations, rewards, *_ = envs.step(np.array([1, 0]))
        assert observations.std() > 0 and rewards.tolist() == [-1.0, -1.0]
        assert not np.array_equal(infos["position"][0], infos["position"][1])
    finally:
        envs.close()
